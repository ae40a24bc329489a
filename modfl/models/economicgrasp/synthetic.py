"""Random scenes in EconomicGrasp's input layout, for tests, benchmarks and smoke runs (not a benchmark dataset).

A table plane 0.6 m in front of the camera with a few boxes on it; the label points of each object are a subset of its
visible surface points expressed in the object frame, so seeds near objects get valid labels. Grasp labels are random
but well-formed (the layout of `collate.py`). The GPD task's real synthetic benchmark lives in `modfl.grasp`.
"""

from __future__ import annotations

import numpy as np


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def synthetic_sample(num_points: int = 4096, num_objects: int = 3, label_points: int = 64, num_views: int = 300,
                     seed: int = 0, table_half_extent: tuple[float, float] = (0.15, 0.12)) -> dict:
    """One scene dict with every key `collate` documents (numpy, camera frame, metres).

    `table_half_extent` sets the visible table (x, y) half sizes; (0.3, 0.25) with 20000 points gives about as many
    5 mm voxels (~11k) as a GraspNet-1B frame, which the benchmarks use.
    """
    rng = np.random.default_rng(seed)
    n_obj_pts = int(num_points * 0.4) // num_objects
    n_table = num_points - n_obj_pts * num_objects
    hx, hy = table_half_extent
    table = np.stack([rng.uniform(-hx, hx, n_table), rng.uniform(-hy, hy, n_table),
                      0.6 + rng.normal(0, 0.001, n_table)], axis=1)
    clouds, objectness, poses, label_pts = [table], [np.zeros(n_table, np.int64)], [], []
    for o in range(num_objects):
        half = rng.uniform(0.015, 0.03, size=3)
        # points on the box surface: pick a face per point, then spread over it
        local = rng.uniform(-1, 1, size=(n_obj_pts, 3)) * half
        face = rng.integers(0, 3, n_obj_pts)
        local[np.arange(n_obj_pts), face] = np.sign(rng.uniform(-1, 1, n_obj_pts)) * half[face]
        rot = _random_rotation(rng)
        centre = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), 0.6 - half.max() - 0.005])
        clouds.append(local @ rot.T + centre)
        objectness.append(np.ones(n_obj_pts, np.int64))
        poses.append(np.concatenate([rot, centre[:, None]], axis=1).astype(np.float32))
        label_pts.append(local[rng.choice(n_obj_pts, size=min(label_points, n_obj_pts), replace=False)])
    cloud = np.concatenate(clouds).astype(np.float32)
    objectness = np.concatenate(objectness)
    graspness = np.where(objectness > 0, rng.uniform(0, 1, num_points), 0.0).astype(np.float32)
    perm = rng.permutation(num_points)
    sample = dict(point_clouds=cloud[perm], objectness_label=objectness[perm], graspness_label=graspness[perm],
                  object_poses_list=poses, grasp_points_list=[], grasp_rotations_list=[], grasp_depth_list=[],
                  grasp_scores_list=[], grasp_widths_list=[], view_graspness_list=[], top_view_index_list=[])
    for pts in label_pts:
        np_ = pts.shape[0]
        vg = rng.uniform(0, 1, size=(np_, num_views)).astype(np.float32)
        sample["grasp_points_list"].append(pts.astype(np.float32))
        sample["view_graspness_list"].append(vg)
        sample["top_view_index_list"].append(np.argsort(-vg, axis=1).astype(np.int64))
        sample["grasp_rotations_list"].append(rng.integers(0, 12, size=(np_, num_views)).astype(np.int64))
        sample["grasp_depth_list"].append(rng.integers(0, 4, size=(np_, num_views)).astype(np.int64))
        sample["grasp_scores_list"].append((rng.integers(0, 11, size=(np_, num_views)) / 10.0).astype(np.float32))
        sample["grasp_widths_list"].append((rng.integers(10, 100, size=(np_, num_views)) / 1000.0).astype(np.float32))
    return sample
