"""Depth image -> point cloud, GraspNet style (graspnet-baseline `utils/data_utils.py` conventions).

Frames: OpenCV camera (x right, y down, z forward), metres. Depth PNGs hold millimetres
(factor_depth = 1000). The organised cloud keeps the image layout so masks can be applied by pixel.
"""

from __future__ import annotations

import numpy as np


def backproject(depth: np.ndarray, K: np.ndarray, factor_depth: float = 1000.0) -> np.ndarray:
    """Organised cloud (H,W,3) float32: z = depth/factor, x = (u-cx) z/fx, y = (v-cy) z/fy."""
    h, w = depth.shape
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    z = depth.astype(np.float32) / np.float32(factor_depth)
    u = np.arange(w, dtype=np.float32)[None, :]
    v = np.arange(h, dtype=np.float32)[:, None]
    x = (u - np.float32(cx)) * z / np.float32(fx)
    y = (v - np.float32(cy)) * z / np.float32(fy)
    return np.stack([x, y, z], axis=-1)


def transform_points(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Apply a 4x4 (or 3x4) rigid transform to (...,3) points."""
    T = np.asarray(T)
    return points @ T[:3, :3].T.astype(points.dtype) + T[:3, 3].astype(points.dtype)


def workspace_mask(cloud: np.ndarray, seg: np.ndarray, cam_to_table: np.ndarray, margin: float = 0.02) -> np.ndarray:
    """Pixels inside the table-frame axis-aligned box of the foreground (seg>0) points, widened by `margin`.

    As upstream, the box takes every seg>0 pixel, including those without depth (they sit at the camera
    centre); this must match how a root's graspness files were made, since their rows follow this mask.
    With no foreground pixel the mask is all False, so callers see an empty frame rather than the whole room.
    """
    fg = seg > 0
    if not fg.any():
        return np.zeros(seg.shape, dtype=bool)
    pts = transform_points(cloud.reshape(-1, 3), cam_to_table).reshape(cloud.shape)
    fg_pts = pts[fg]
    lo = fg_pts.min(axis=0) - margin
    hi = fg_pts.max(axis=0) + margin
    return np.all((pts > lo) & (pts < hi), axis=-1)


def frame_cloud(depth: np.ndarray, seg: np.ndarray, K: np.ndarray, factor_depth: float,
                cam_to_table: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """A frame's organised cloud and the mask of the points it keeps: valid depth and, given the camera-to-table
    pose (upstream's remove_outlier), inside the workspace box. Graspness rows follow exactly this mask."""
    cloud = backproject(depth, K, factor_depth)
    mask = depth > 0
    if cam_to_table is not None:
        mask &= workspace_mask(cloud, seg, cam_to_table)
    return cloud, mask


def sample_indices(n_available: int, n_points: int, rng: np.random.Generator) -> np.ndarray:
    """Upstream rule: without replacement when possible, else every point once plus random repeats."""
    if n_available <= 0:
        raise ValueError("cannot sample from an empty cloud")
    if n_available >= n_points:
        return rng.choice(n_available, n_points, replace=False)
    extra = rng.choice(n_available, n_points - n_available, replace=True)
    return np.concatenate([np.arange(n_available), extra])
