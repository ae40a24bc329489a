"""Grasp NMS: KD-tree implementation against a plain greedy O(N²) reference."""

import numpy as np
import pytest

from modfl.grasp.geometry import make_grasp_array, rotation_about_x, viewpoint_params_to_matrix
from modfl.grasp.nms import grasp_nms


def reference_nms(g, t_thr=0.03, r_thr=np.pi / 6):
    order = np.argsort(-g[:, 0], kind="stable")
    kept = []
    for idx in order:
        ok = True
        for k in kept:
            dt = np.linalg.norm(g[idx, 13:16] - g[k, 13:16])
            tr = np.sum(g[idx, 4:13] * g[k, 4:13])
            ang = np.arccos(np.clip((tr - 1) / 2, -1, 1))
            if dt < t_thr and ang < r_thr:
                ok = False
                break
        if ok:
            kept.append(idx)
    return np.array(kept, dtype=np.int64)


def test_nms_matches_greedy_reference():
    rng = np.random.default_rng(3)
    n = 400
    rot = viewpoint_params_to_matrix(rng.normal(size=(n, 3)) * [0.3, 0.3, 1.0], rng.uniform(0, np.pi, n))
    g = make_grasp_array(rng.random(n), 0.05, 0.02, rot, rng.uniform(-0.05, 0.05, size=(n, 3)))
    kept = grasp_nms(g)
    np.testing.assert_array_equal(kept, reference_nms(g))
    assert 10 < len(kept) < n


def test_nms_chain_is_greedy_not_transitive():
    # a (0.9) suppresses b (0.8, 2.5 cm away); c (0.7) is 2.5 cm from b but 5 cm from a:
    # b was suppressed, so it cannot suppress c → keep a and c.
    g = make_grasp_array([0.8, 0.9, 0.7], 0.05, 0.02, np.tile(np.eye(3), (3, 1, 1)), [[0.025, 0, 0], [0, 0, 0], [0.05, 0, 0]])
    assert grasp_nms(g).tolist() == [1, 2]


@pytest.mark.parametrize("dist, angle, suppressed", [(0.0299, 0.0, True), (0.0301, 0.0, False), (0.0, 0.52, True), (0.0, 0.53, False)])
def test_nms_thresholds(dist, angle, suppressed):
    # 30° = 0.5236 rad
    rot = np.stack([np.eye(3), rotation_about_x(angle)])
    g = make_grasp_array([0.9, 0.8], 0.05, 0.02, rot, [[0, 0, 0], [dist, 0, 0]])
    assert len(grasp_nms(g)) == (1 if suppressed else 2)
