"""Depth back-projection, workspace mask and sampling against hand-computed values."""

import numpy as np

from modfl.grasp.pointcloud import backproject, sample_indices, transform_points, workspace_mask


def test_backprojection_matches_hand_computed_points():
    K = np.array([[500.0, 0, 2.0], [0, 400.0, 1.0], [0, 0, 1]])
    depth = np.zeros((3, 5), dtype=np.uint16)
    depth[0, 0] = 1000  # u=0, v=0 at 1 m
    depth[2, 4] = 500  # u=4, v=2 at 0.5 m
    depth[1, 2] = 250  # the principal point at 0.25 m
    cloud = backproject(depth, K, 1000.0)
    assert cloud.shape == (3, 5, 3) and cloud.dtype == np.float32
    np.testing.assert_allclose(cloud[0, 0], [(0 - 2) * 1.0 / 500, (0 - 1) * 1.0 / 400, 1.0], rtol=1e-6)
    np.testing.assert_allclose(cloud[2, 4], [(4 - 2) * 0.5 / 500, (2 - 1) * 0.5 / 400, 0.5], rtol=1e-6)
    np.testing.assert_allclose(cloud[1, 2], [0.0, 0.0, 0.25], atol=1e-9)
    assert (cloud[depth == 0] == 0).all()


def test_workspace_mask_is_the_foreground_box_plus_margin():
    # identity camera->table: the box is taken directly in camera coordinates
    cloud = np.zeros((1, 4, 3), dtype=np.float32)
    cloud[0, :, 0] = [0.0, 0.1, 0.115, 0.2]
    cloud[0, :, 2] = 0.5
    seg = np.array([[1, 1, 0, 0]], dtype=np.uint8)
    m = workspace_mask(cloud, seg, np.eye(4), margin=0.02)
    # x range of the foreground is [0, 0.1]; 0.115 is inside +2 cm, 0.2 is outside
    np.testing.assert_array_equal(m, [[True, True, True, False]])
    assert not workspace_mask(cloud, np.zeros_like(seg), np.eye(4)).any()


def test_transform_points_applies_rotation_then_translation():
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    T[:3, 3] = [1, 2, 3]
    np.testing.assert_allclose(transform_points(np.array([[1.0, 0, 0]]), T), [[1, 3, 3]])


def test_sampling_without_and_with_replacement():
    rng = np.random.default_rng(0)
    idx = sample_indices(100, 30, rng)
    assert len(set(idx.tolist())) == 30
    idx = sample_indices(10, 25, rng)
    assert len(idx) == 25 and set(idx[:10].tolist()) == set(range(10)) and idx.max() < 10
