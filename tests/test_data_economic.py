"""EconomicGrasp economic labels and GSNet graspness on hand-built label arrays."""

import numpy as np

from modfl.grasp.economic import economic_labels, frame_graspness, object_point_graspness


def _labels():
    mu = np.full((3, 300, 12, 4), -1.0, dtype=np.float32)
    width = np.zeros((3, 300, 12, 4), dtype=np.float32)
    # point 0: view 7 has a great grasp (mu 0.2) at angle 3 depth 2, and a worse one (0.6) at angle 5 depth 0
    mu[0, 7, 3, 2], width[0, 7, 3, 2] = 0.2, 0.0456
    mu[0, 7, 5, 0], width[0, 7, 5, 0] = 0.6, 0.03
    # view 9: two grasps with mu <= 0.6 -> the highest view graspness
    mu[0, 9, 1, 1], width[0, 9, 1, 1] = 0.4, 0.05
    mu[0, 9, 2, 1], width[0, 9, 2, 1] = 0.5, 0.05
    # view 11: good grasp but too wide -> score 0
    mu[0, 11, 0, 0], width[0, 11, 0, 0] = 0.3, 0.12
    # point 1: only mu = 0.8 grasps -> pruned (needs 0 < mu <= 0.4)
    mu[1, 2, 0, 0] = 0.8
    # point 2: a good grasp that collides in the scene -> pruned
    mu[2, 4, 0, 0] = 0.2
    col = np.zeros(mu.shape, dtype=bool)
    col[2, 4, 0, 0] = True
    pts = np.arange(9, dtype=np.float32).reshape(3, 3)
    return pts, mu, width, col


def test_economic_selection_pruning_and_ordering():
    pts, mu, width, col = _labels()
    e = economic_labels([pts], [mu], [width], [col])
    assert e["points"].shape == (1, 3) and np.array_equal(e["points"][0], pts[0])
    assert e["pointid"].tolist() == [0]
    vg = e["vgraspness"][0]
    # counts of (angle,depth) with 0<mu<=0.6 per view: v7 -> 2, v9 -> 2, v11 -> 1; min-max over views
    assert vg[7] == vg[9] and vg[7] > vg[11] > 0 and vg[0] == 0
    np.testing.assert_allclose(vg[7], 2 / 48 / (2 / 48 + 1e-5), rtol=1e-5)
    top = e["topview"][0].astype(int)
    assert sorted(top.tolist()) == list(range(300)) and top[:3].tolist() == [7, 9, 11]  # stable on ties
    # column j belongs to view top[j]; view 7: best = angle 3, depth 2, s = 1.1 - 0.2 = 0.9 -> uint8(8.99..) = 8
    j7 = int(np.flatnonzero(top == 7)[0])
    assert (e["rotations"][0, j7], e["depth"][0, j7]) == (3, 2)
    assert e["scores"][0, j7] in (8, 9) and e["scores"][0, j7] == np.uint8(np.float32(np.float32(1.1) - np.float32(0.2)) * np.float32(10))
    assert e["widths"][0, j7] == 45  # 45.6 mm truncated, as upstream
    j9 = int(np.flatnonzero(top == 9)[0])
    assert e["rotations"][0, j9] == 1 and e["scores"][0, j9] == np.uint8(np.float32(0.7) * np.float32(10))
    j11 = int(np.flatnonzero(top == 11)[0])
    assert e["scores"][0, j11] == 0  # wider than the gripper: no score
    assert e["rotations"].dtype == np.uint8 and e["topview"].dtype == np.uint16 and e["vgraspness"].dtype == np.float32


def test_multiple_objects_keep_their_index_and_empty_scene():
    pts, mu, width, col = _labels()
    e = economic_labels([pts, pts], [mu, mu], [width, width], [col, col])
    assert e["pointid"].tolist() == [0, 1]
    e = economic_labels([pts[1:2]], [mu[1:2]], [width[1:2]], [col[1:2]])
    assert e["points"].shape == (0, 3) and e["topview"].shape == (0, 300)


def test_graspness_counts_collision_free_grasps_up_to_mu_08():
    pts, mu, width, col = _labels()
    g = object_point_graspness(mu, col)
    np.testing.assert_allclose(g, np.array([5, 1, 0]) / 14400)
    cloud = np.array([[0.1, 1, 2], [3, 4, 5.2], [6, 7, 8.1], [0, 1, 2.3]])
    fg = frame_graspness(cloud, pts, g)
    assert fg.shape == (4, 1) and fg.dtype == np.float32
    np.testing.assert_allclose(fg[:, 0], [1.0, 0.2, 0.0, 1.0])  # min-max over the frame


def test_rebuilding_training_labels_of_a_root_reproduces_them(tmp_path_factory, tmp_path):
    import shutil

    import pytest

    pytest.importorskip("open3d")
    from modfl.grasp import layout
    from modfl.grasp.labelgen import build_training_labels
    from modfl.grasp.synth.generate import prepare_synthetic

    src = prepare_synthetic(tmp_path_factory.getbasetemp() / "data-cache", "ci", procs=1, progress=False)
    root = tmp_path / "r"
    shutil.copytree(src, root)
    shutil.rmtree(root / layout.ECONOMIC_DIR)
    shutil.rmtree(root / "graspness")
    n = build_training_labels(root, scene_ids=[0, 100])
    assert n == 2 * (1 + 2)  # per scene: one economic file + one graspness file per view
    for s in (0, 100):
        a, b = layout.economic_label_path(src, s), layout.economic_label_path(root, s)
        assert a.read_bytes() == b.read_bytes()
        for ann in (0, 1):
            ga = np.load(layout.frame_paths(src, s, "kinect", ann)["graspness"]).astype(np.float32)
            gb = np.load(layout.frame_paths(root, s, "kinect", ann)["graspness"]).astype(np.float32)
            assert ga.shape == gb.shape
            assert np.mean(np.abs(ga - gb) > 1e-3) < 0.01  # only float32-pose ties can pick another neighbour
    assert build_training_labels(root, scene_ids=[0, 100]) == 0  # nothing left to do
