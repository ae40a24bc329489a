"""Grasp NMS memory is O(N·k), not O(pairs): a dump of duplicate grasps used to need ~N²/2 candidate pairs
(2 M duplicates: 17.5 GB). The keep-and-query pass gives the same kept set as the pair pass."""

import subprocess
import sys

import numpy as np
import pytest

from modfl.grasp import nms
from modfl.grasp.geometry import COL_SCORE, COLS_ROTATION, COLS_TRANSLATION


def _random_grasps(rng, m):
    from scipy.spatial.transform import Rotation
    g = np.zeros((m, 17))
    g[:, COL_SCORE] = rng.random(m)
    g[:, COLS_TRANSLATION] = rng.random((m, 3)) * 0.2
    q = rng.normal(size=(m, 4))
    g[:, COLS_ROTATION] = Rotation.from_quat(q / np.linalg.norm(q, axis=1, keepdims=True)).as_matrix().reshape(m, 9)
    return g


@pytest.mark.parametrize("seed", range(3))
def test_query_pass_keeps_exactly_what_the_pair_pass_keeps(monkeypatch, seed):
    g = _random_grasps(np.random.default_rng(seed), 2000)
    g[1000:1100, 4:] = g[0, 4:]              # a block of exact duplicates of one grasp, with other scores
    pairs = nms.grasp_nms(g)
    monkeypatch.setattr(nms, "PAIRS_PER_GRASP", -1)     # force the keep-and-query pass
    query = nms.grasp_nms(g)
    assert np.array_equal(pairs, query)


def test_duplicate_dump_nms_memory_is_linear():
    # 100 k duplicates: the pair pass would hold 5e9 pairs (80 GB); peak RSS growth must stay near the input's size
    code = """
import resource, numpy as np
from modfl.grasp.nms import grasp_nms
n = 100_000
g = np.zeros((n, 17), np.float32)
g[:, 0] = np.random.default_rng(0).random(n)
g[:, 4:13] = np.eye(3, dtype=np.float32).reshape(-1)
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
kept = grasp_nms(g)
print(len(kept), (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    kept, grown_mb = r.stdout.split()
    assert int(kept) == 1
    assert float(grown_mb) < 200, f"NMS of 100 k duplicates grew RSS by {grown_mb} MB"
