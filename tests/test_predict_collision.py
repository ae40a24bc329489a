"""Model-free collision filter (graspnet-baseline's ModelFreeCollisionDetector semantics): the vectorised torch
version against a plain per-grasp reference written from the box definitions, hand-placed points in each box,
open3d's voxel downsampling, chunking and (when present) CUDA."""

import numpy as np
import pytest
import torch

from modfl.grasp.collision import CollisionConfig, detect_collisions, filter_collisions, voxel_downsample
from modfl.grasp.geometry import viewpoint_params_to_matrix


def make_grasps(rng, n, centre=(0.0, 0.0, 0.5), spread=0.05):
    rot = viewpoint_params_to_matrix(rng.normal(size=(n, 3)), rng.uniform(0, np.pi, n))
    g = np.zeros((n, 17), np.float32)
    g[:, 0] = rng.uniform(0, 1, n)
    g[:, 1] = rng.uniform(0.0, 0.1, n)
    g[:, 2] = 0.02
    g[:, 3] = rng.choice([0.01, 0.02, 0.03, 0.04], n)
    g[:, 4:13] = rot.reshape(n, 9)
    g[:, 13:16] = np.asarray(centre) + rng.normal(scale=spread, size=(n, 3))
    g[:, 16] = -1
    return g


def reference(scene, grasps, voxel, approach_dist, thresh, empty_thresh):
    """One grasp at a time, one mask per box, float64 (the upstream detector's arithmetic)."""
    fw, fl = 0.01, 0.06
    a = max(approach_dist, fw)
    ious, coll, empty = [], [], []
    for g in grasps.astype(np.float64):
        w, h, d = g[1], g[2], g[3]
        q = (scene - g[13:16]) @ g[4:13].reshape(3, 3)
        x, y, z = q[:, 0], q[:, 1], q[:, 2]
        zin = (z > -h / 2) & (z < h / 2)
        fx = (x > d - fl) & (x < d)
        left = zin & fx & (y > -(w / 2 + fw)) & (y < -w / 2)
        right = zin & fx & (y < w / 2 + fw) & (y > w / 2)
        ywide = (y > -(w / 2 + fw)) & (y < w / 2 + fw)
        bottom = zin & ywide & (x <= d - fl) & (x > d - fl - fw)
        shift = zin & ywide & (x <= d - fl - fw) & (x > d - fl - fw - a)
        vol = (2 * h * fl * fw + h * (w + 2 * fw) * fw + h * (w + 2 * fw) * a) / voxel ** 3
        iou = (left | right | bottom | shift).sum() / (vol + 1e-6)
        ious.append(iou)
        coll.append(iou > thresh)
        inner = zin & fx & ~(y < -w / 2) & ~(y > w / 2)
        inner_vol = h * fl * w / voxel ** 3
        empty.append(True if inner_vol == 0 else inner.sum() / inner_vol < empty_thresh)
    return np.array(ious), np.array(coll), np.array(empty)


def test_matches_reference_on_random_scenes():
    rng = np.random.default_rng(3)
    scene = (np.array([0.0, 0.0, 0.5]) + rng.normal(scale=0.06, size=(3000, 3))).astype(np.float32)
    grasps = make_grasps(rng, 300)
    for approach, thresh, empty_thresh in ((0.05, 0.01, 0.1), (0.003, 0.05, 0.01)):
        cfg = CollisionConfig(collision_thresh=thresh, voxel_size=0.01, approach_dist=approach, empty_thresh=empty_thresh)
        iou, coll, empty = reference(scene.astype(np.float64), grasps, 0.01, approach, thresh, empty_thresh)
        assert 0 < coll.sum() < len(grasps) and 0 < empty.sum() < len(grasps)  # both outcomes occur
        for method in ("tree", "dense"):  # the CPU's KD-tree path and the accelerator's dense path
            res = detect_collisions(torch.from_numpy(scene), grasps, cfg, method=method)
            np.testing.assert_allclose(res.iou, iou, rtol=1e-5, atol=1e-6)
            assert (res.collision == coll).all() and (res.empty == empty).all(), method


def _one_grasp(width=0.06, depth=0.02):
    g = np.zeros((1, 17), np.float32)
    g[0, 1], g[0, 2], g[0, 3] = width, 0.02, depth
    g[0, 4:13] = np.eye(3).reshape(9)  # gripper-local = camera coordinates around t = 0
    return g


@pytest.mark.parametrize("point,collides", [
    ((0.0, 0.035, 0.0), True),      # in a finger: d − L < x < d, w/2 < |y| < w/2 + f
    ((0.0, -0.035, 0.0), True),     # the other finger
    ((-0.045, 0.0, 0.0), True),     # the bottom plate: d − L − f < x ≤ d − L
    ((-0.09, 0.0, 0.0), True),      # the shifting box along the approach path
    ((0.0, 0.0, 0.0), False),       # between the fingers: that is what a grasp closes on
    ((-0.13, 0.0, 0.0), False),     # behind the approach path (x < d − L − f − a)
    ((0.0, 0.035, 0.011), False),   # above the fingers (|z| ≥ h/2)
    ((0.025, 0.035, 0.0), False),   # beyond the fingertips (x ≥ d)
])
def test_each_box(point, collides):
    scene = torch.tensor([point], dtype=torch.float32)
    res = detect_collisions(scene, _one_grasp(), CollisionConfig(collision_thresh=1e-9))
    assert bool(res.collision[0]) is collides


def test_approach_distance_is_at_least_a_finger_width():
    scene = torch.tensor([[-0.055, 0.0, 0.0]], dtype=torch.float32)  # 0.5 cm behind the bottom plate
    res = detect_collisions(scene, _one_grasp(), CollisionConfig(collision_thresh=1e-9, approach_dist=0.0))
    assert res.collision[0]  # upstream clamps the shifting box to max(approach_dist, finger_width) = 1 cm


def test_threshold_is_a_point_density():
    # 20 points in a finger: ratio 20 / volume (volume in voxels); above a threshold just below it, not above
    g = _one_grasp()
    pts = torch.tensor([[0.0, 0.032 + 0.0002 * i, 0.0] for i in range(20)], dtype=torch.float32)
    iou = float(detect_collisions(pts, g, CollisionConfig()).iou[0])
    volume = 0.02 * (2 * 0.06 * 0.01 + (0.06 + 0.02) * 0.01 + (0.06 + 0.02) * 0.05) / 0.01 ** 3
    assert iou == pytest.approx(20 / volume, rel=1e-5)
    assert detect_collisions(pts, g, CollisionConfig(collision_thresh=iou * 0.99)).collision[0]
    assert not detect_collisions(pts, g, CollisionConfig(collision_thresh=iou * 1.01)).collision[0]


def test_voxel_downsample_matches_open3d():
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.2, 0.2, size=(5000, 3))
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(pts)
    ref = np.asarray(pcd.voxel_down_sample(0.02).points)
    ours = voxel_downsample(torch.from_numpy(pts), 0.02).numpy()
    key = lambda a: a[np.lexsort(a.T[::-1])]  # noqa: E731 - order is unspecified in both
    assert ours.shape == ref.shape and ours.shape[0] < len(pts)
    np.testing.assert_allclose(key(ours), key(ref), atol=1e-12)


def test_chunking_and_filter_keep_order():
    rng = np.random.default_rng(5)
    scene = (np.array([0.0, 0.0, 0.5]) + rng.normal(scale=0.05, size=(2000, 3))).astype(np.float32)
    grasps = make_grasps(rng, 200)
    cfg = CollisionConfig()
    ds = voxel_downsample(torch.from_numpy(scene), cfg.voxel_size)
    for method in ("tree", "dense"):
        whole = detect_collisions(ds, grasps, cfg, method=method)
        small = detect_collisions(ds, grasps, cfg, chunk_elems=7000, method=method)  # a few grasps per chunk
        assert (whole.collision == small.collision).all()
        np.testing.assert_array_equal(whole.iou, small.iou)
    kept, res = filter_collisions(scene, grasps, cfg)
    np.testing.assert_array_equal(kept, grasps[~res.rejected])  # kept rows stay in input order
    assert 0 < len(kept) < len(grasps)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_agrees_with_cpu():
    rng = np.random.default_rng(9)
    scene = (np.array([0.0, 0.0, 0.5]) + rng.normal(scale=0.05, size=(4000, 3))).astype(np.float32)
    grasps = make_grasps(rng, 500)
    cpu = filter_collisions(scene, grasps, CollisionConfig(empty_thresh=0.05), "cpu")[1]
    gpu = filter_collisions(scene, grasps, CollisionConfig(empty_thresh=0.05), "cuda")[1]
    assert (cpu.collision == gpu.collision).mean() > 0.99 and (cpu.empty == gpu.empty).mean() > 0.99
