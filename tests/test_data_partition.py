"""Federated scene partitioning: disjoint, sized, seeded; non-IID by object family."""

import numpy as np
import pytest

from modfl.errors import ConfigError
from modfl.grasp.partition import partition_scenes


def _mix(n=100, kinds=("box", "cylinder", "sphere", "cone"), seed=0):
    rng = np.random.default_rng(seed)
    out = {}
    for s in range(n):
        w = rng.dirichlet(np.full(len(kinds), 0.5))
        out[s] = dict(zip(kinds, w))
    return out


@pytest.mark.parametrize("mode", ["iid", "family"])
def test_paper_setting_20_clients_x_5_scenes_is_disjoint(mode):
    parts = partition_scenes(range(100), 20, 5, mode=mode, seed=0, family_mix=_mix())
    assert len(parts) == 20 and all(len(p) == 5 for p in parts)
    flat = [s for p in parts for s in p]
    assert len(set(flat)) == 100 and set(flat) == set(range(100))
    assert parts == partition_scenes(range(100), 20, 5, mode=mode, seed=0, family_mix=_mix())
    assert parts != partition_scenes(range(100), 20, 5, mode=mode, seed=1, family_mix=_mix())


def test_fewer_scenes_used_than_available():
    parts = partition_scenes(range(100), 4, 3, seed=2)
    flat = [s for p in parts for s in p]
    assert len(flat) == len(set(flat)) == 12


def test_family_mode_makes_clients_more_homogeneous_than_iid():
    mix = _mix()
    kinds = sorted(next(iter(mix.values())))

    def purity(parts):
        # mean over clients of the share of its scenes whose dominant kind is the client's most common one
        vals = []
        for p in parts:
            dom = [max(kinds, key=lambda k: mix[s][k]) for s in p]
            vals.append(max(dom.count(k) for k in kinds) / len(p))
        return float(np.mean(vals))

    fam = purity(partition_scenes(range(100), 20, 5, mode="family", family_mix=mix))
    iid = purity(partition_scenes(range(100), 20, 5, mode="iid", family_mix=mix))
    assert fam > 0.9 and fam > iid + 0.2


def test_bad_requests_are_config_errors():
    with pytest.raises(ConfigError, match="need 30"):
        partition_scenes(range(20), 10, 3)
    with pytest.raises(ConfigError, match="unknown partition mode"):
        partition_scenes(range(20), 2, 3, mode="dirichlet")
    with pytest.raises(ConfigError, match="family mix"):
        partition_scenes(range(20), 2, 3, mode="family")
    with pytest.raises(ConfigError, match="duplicates"):
        partition_scenes([1, 1, 2], 1, 1)


def test_family_mix_from_a_synthetic_root(tmp_path_factory):
    pytest.importorskip("open3d")
    from modfl.grasp.partition import scene_family_mix
    from modfl.grasp.synth.generate import prepare_synthetic

    root = prepare_synthetic(tmp_path_factory.getbasetemp() / "data-cache", "ci", procs=1, progress=False)
    mix = scene_family_mix(root, [0, 1, 2])
    assert set(mix) == {0, 1, 2}
    for m in mix.values():
        assert abs(sum(m.values()) - 1) < 1e-9 and set(m) <= {"box", "cylinder", "sphere", "ellipsoid", "capsule", "cone"}
    parts = partition_scenes([0, 1, 2], 3, 1, mode="family", family_mix=mix)
    assert sorted(s for p in parts for s in p) == [0, 1, 2]
