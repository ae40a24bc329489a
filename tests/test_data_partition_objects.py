"""Partition by objects (`partition = "objects"`, Dirichlet alpha): the IID limit, object concentration, coverage,
and a GraspNet-layout root partitioned by the objects its scenes list."""

import math
import shutil

import numpy as np
import pytest

from modfl.errors import ConfigError
from modfl.grasp.partition import object_histograms, object_skew, partition_scenes, read_scene_objects


def _planted(n_scenes=100, groups=4, per_group=5, per_scene=3, seed=0):
    """Scenes that each hold `per_scene` objects of one of `groups` disjoint object groups (scene s: group s % groups)."""
    rng = np.random.default_rng(seed)
    return {s: sorted(int(o) for o in (s % groups) * per_group + rng.choice(per_group, per_scene, replace=False))
            for s in range(n_scenes)}


def _mixed(n_scenes=100, n_objects=18, seed=0):
    """The default synthetic preset's shape: 5-10 of 18 objects per scene."""
    rng = np.random.default_rng(seed)
    return {s: sorted(int(o) for o in rng.choice(n_objects, rng.integers(5, 11), replace=False))
            for s in range(n_scenes)}


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("shape", [(20, 4, 5), (100, 20, 5), (100, 4, 3), (20, 20, 1)])
def test_alpha_infinity_is_todays_iid_split_exactly(seed, shape):
    n_scenes, n, k = shape
    objs = _mixed(n_scenes)
    iid = partition_scenes(range(n_scenes), n, k, mode="iid", seed=seed)
    assert partition_scenes(range(n_scenes), n, k, mode="objects", alpha=math.inf, seed=seed,
                            scene_objects=objs) == iid
    # the limit, not only the special case: huge finite alpha lands on the same split through the assignment
    assert partition_scenes(range(n_scenes), n, k, mode="objects", alpha=1e13, seed=seed, scene_objects=objs) == iid


@pytest.mark.parametrize("alpha", [0.05, 0.3, 1.0, 10.0, 1e13, math.inf])
@pytest.mark.parametrize("shape", [(100, 20, 5), (100, 4, 5), (20, 4, 5)])
def test_every_scene_assigned_at_most_once_k_per_client(alpha, shape):
    n_scenes, n, k = shape
    parts = partition_scenes(range(n_scenes), n, k, mode="objects", alpha=alpha, seed=3, scene_objects=_mixed(n_scenes))
    flat = [s for p in parts for s in p]
    assert len(parts) == n and all(len(p) == k and p == sorted(p) for p in parts)
    assert len(flat) == len(set(flat)) == n * k and set(flat) <= set(range(n_scenes))
    if n * k == n_scenes:
        assert set(flat) == set(range(n_scenes))      # all used: every scene exactly once


def test_small_alpha_gives_each_robot_its_own_objects_on_a_fixed_seed():
    """Scenes of 4 disjoint object groups: at alpha = 0.3 the clients' scenes come from fewer groups and their object
    histograms are far from the pool's; at alpha = inf (IID) they mix the groups."""
    objs = _planted()
    small = partition_scenes(range(100), 4, 5, mode="objects", alpha=0.3, seed=1, scene_objects=objs)
    iid = partition_scenes(range(100), 4, 5, mode="iid", seed=1)
    assert [sorted({s % 4 for s in p}) for p in small] == [[2, 3], [2], [1], [0, 1]]
    assert [max(sum(s % 4 == g for s in p) for g in range(4)) for p in small] == [3, 5, 5, 4]    # of 5 scenes
    assert [sorted({s % 4 for s in p}) for p in iid] == [[0, 2], [0, 1, 2, 3], [0, 2, 3], [0, 1, 3]]
    # total variation between each client's and the pooled object distribution (1 - 1/n = 0.75 at most)
    assert object_skew(small, objs) == pytest.approx(0.6125)
    assert object_skew(iid, objs) == pytest.approx(0.4)
    mean_skew = {a: np.mean([object_skew(partition_scenes(range(100), 4, 5, mode="objects", alpha=a, seed=s,
                                                          scene_objects=objs), objs) for s in range(8)])
                 for a in (0.3, math.inf)}
    assert mean_skew[0.3] > mean_skew[math.inf] + 0.15


def test_concentration_falls_with_alpha_on_average():
    objs = _mixed()
    skew = {a: np.mean([object_skew(partition_scenes(range(100), 4, 5, mode="objects", alpha=a, seed=s,
                                                     scene_objects=objs), objs) for s in range(8)])
            for a in (0.1, 1.0, 10.0, math.inf)}
    assert skew[0.1] > skew[1.0] > skew[10.0] > skew[math.inf]
    # scenes holding 5-10 of 18 objects are all alike: even alpha = 0.1 skews clients only ~1.6x the IID level
    assert 1.4 * skew[math.inf] < skew[0.1] < 1.8 * skew[math.inf]


def test_bad_alpha_and_missing_objects_are_one_line_config_errors():
    objs = _mixed(20)
    for bad in (0, -1.0, float("nan"), None):
        with pytest.raises(ConfigError, match="must be > 0") as e:
            partition_scenes(range(20), 4, 5, mode="objects", alpha=bad, scene_objects=objs)
        assert "\n" not in str(e.value) and "partition iid" in str(e.value)
    with pytest.raises(ConfigError, match="object ids"):
        partition_scenes(range(20), 4, 5, mode="objects", alpha=0.3)
    with pytest.raises(ConfigError, match="no object ids for scenes \\[3\\]"):
        partition_scenes(range(20), 4, 5, mode="objects", alpha=0.3, scene_objects={**objs, 3: []})
    with pytest.raises(ConfigError, match="iid, family, objects"):
        partition_scenes(range(20), 4, 5, mode="dirichlet")


def test_histograms_count_each_scene_object_once():
    objs = {0: [1, 2], 1: [2, 3], 2: [1, 3], 3: [5]}
    ids, h = object_histograms([[0, 1], [2, 3]], objs)
    assert ids == [1, 2, 3, 5]
    assert h.tolist() == [[1, 2, 1, 0], [1, 0, 1, 1]]


def test_a_graspnet_layout_root_is_partitioned_by_the_objects_its_scenes_list(tmp_path_factory, tmp_path):
    """A real-layout root (the ci fixture with its modfl library files removed, as a download has none): the scenes'
    own object_id_list.txt is all the objects mode needs."""
    pytest.importorskip("open3d")
    from modfl.grasp import layout
    from modfl.grasp.synth.generate import prepare_synthetic

    pristine = prepare_synthetic(tmp_path_factory.getbasetemp() / "data-cache", "ci", procs=1, progress=False)
    root = tmp_path / "graspnet"
    shutil.copytree(pristine, root)
    (root / layout.LIBRARY_JSON).unlink()
    (root / layout.MANIFEST_NAME).unlink()
    train = [s for s in sorted(read_scene_objects(root)) if s in layout.split_range("train")]
    objs = read_scene_objects(root, train)
    assert train == [0, 1, 2]
    for s in train:
        assert objs[s] == [int(t) for t in (layout.scene_dir(root, s) / "object_id_list.txt").read_text().split()]
    parts = partition_scenes(train, 3, 1, mode="objects", alpha=0.3, seed=0, scene_objects=objs)
    assert sorted(s for p in parts for s in p) == train
    assert partition_scenes(train, 3, 1, mode="objects", alpha=math.inf, seed=0, scene_objects=objs) == \
        partition_scenes(train, 3, 1, mode="iid", seed=0)
    (layout.scene_dir(root, 1) / "object_id_list.txt").write_text("a b\n")
    from modfl.errors import DataError
    with pytest.raises(DataError, match="object_id_list.txt: malformed"):
        read_scene_objects(root, train)
