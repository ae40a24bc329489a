"""The GraspNet parallel-jaw gripper model: collision and empty-grasp checks, vectorised over grasps.

Gripper-local coordinates of a point p for a grasp (R, t) are q = (p − t)ᵀR: x along the approach,
y along the closing axis, z along the finger height. With width w and depth d the gripper is three
boxes (graspnetAPI's evaluation model; there is no approach-path volume):

* fingers:  |q_z| < h/2,  −depth_base < q_x < d,  w/2 < |q_y| < w/2 + finger_width
* bottom:   |q_z| < h/2,  −depth_base − finger_width < q_x < −depth_base,  |q_y| < w/2 + finger_width
* inside (the closing region): |q_z| < h/2, −depth_base < q_x < d, |q_y| ≤ w/2

A grasp *collides* if any point is in the fingers or the bottom, and is *empty* if fewer than
``empty_thresh`` points are inside. All inequalities follow graspnetAPI (strict except the inner |q_y| ≤ w/2).

The table can be checked analytically against a plane instead of a grid of table points: the gripper's
bounding box corners are all corners of the U shape, so the minimum signed height over that box is exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class GripperModel:
    """Gripper dimensions in metres (GraspNet's defaults)."""

    height: float = 0.02
    finger_width: float = 0.01
    depth_base: float = 0.02
    max_width: float = 0.10
    empty_thresh: int = 10

    def reach(self, widths: np.ndarray, depths: np.ndarray) -> np.ndarray:
        """Radius of a sphere around the grasp point containing the whole gripper, per grasp."""
        x = np.maximum(np.abs(depths), self.depth_base + self.finger_width)
        y = np.asarray(widths) / 2 + self.finger_width
        return np.sqrt(x * x + y * y + (self.height / 2) ** 2)


GRASPNET_GRIPPER = GripperModel()


@dataclass(frozen=True)
class GripperCheck:
    """Per-grasp outcome of a point-cloud check."""

    collision: np.ndarray  # (G,) bool, a point lies in a finger or the bottom
    inner_count: np.ndarray  # (G,) int, points in the closing region
    empty: np.ndarray  # (G,) bool, inner_count < empty_thresh

    @property
    def failed(self) -> np.ndarray:
        """Collision or empty: graspnetAPI scores such a grasp −1."""
        return self.collision | self.empty


def classify_local_points(local: np.ndarray, widths: np.ndarray, depths: np.ndarray, gripper: GripperModel = GRASPNET_GRIPPER):
    """(body, inner) boolean masks for gripper-local points; widths/depths broadcast against local[..., 0]."""
    qx, qy, qz = local[..., 0], local[..., 1], local[..., 2]
    half = np.asarray(widths) / 2
    outer = half + gripper.finger_width
    in_z = np.abs(qz) < gripper.height / 2
    in_finger_x = (qx > -gripper.depth_base) & (qx < depths)
    in_outer_y = (qy > -outer) & (qy < outer)
    beside = (qy < -half) | (qy > half)
    fingers = in_z & in_finger_x & in_outer_y & beside
    bottom = in_z & in_outer_y & (qx > -(gripper.depth_base + gripper.finger_width)) & (qx < -gripper.depth_base)
    inner = in_z & in_finger_x & ~beside
    return fingers | bottom, inner


def check_points(
    points: np.ndarray,
    rotations: np.ndarray,
    translations: np.ndarray,
    widths: np.ndarray,
    depths: np.ndarray,
    gripper: GripperModel = GRASPNET_GRIPPER,
    tree: cKDTree | None = None,
    chunk: int = 20000,
) -> GripperCheck:
    """Collision / empty check of G grasps against an (M, 3) point cloud in the grasps' frame.

    Only points within the gripper's reach of each grasp point are examined (KD-tree ball query), so
    the cost scales with the number of nearby (grasp, point) pairs, not G·M. Pass a prebuilt ``tree``
    over ``points`` to reuse it across calls. Grasps are processed ``chunk`` at a time to bound memory.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    translations = np.asarray(translations, dtype=np.float64).reshape(-1, 3)
    n = rotations.shape[0]
    widths = np.broadcast_to(np.asarray(widths, dtype=np.float64), (n,))
    depths = np.broadcast_to(np.asarray(depths, dtype=np.float64), (n,))
    body_count = inner_count = np.zeros(n, dtype=np.int64)
    if n and len(points):
        tree = cKDTree(points) if tree is None else tree
        radius = gripper.reach(widths, depths)
        body_count, inner_count = count_gripper_points(
            tree, points, rotations, translations, radius, chunk,
            lambda local, gi: classify_local_points(local, widths[gi], depths[gi], gripper))
    collision = body_count > 0
    return GripperCheck(collision=collision, inner_count=inner_count, empty=inner_count < gripper.empty_thresh)


def count_gripper_points(tree: cKDTree, points: np.ndarray, rotations: np.ndarray, translations: np.ndarray,
                         radius: np.ndarray, chunk: int, classify) -> tuple[np.ndarray, np.ndarray]:
    """(G,) counts of the points in each grasp's gripper body and in its closing region, by KD-tree ball query.

    Only the points of `tree` (built over `points`) within `radius[g]` of grasp g's point `translations[g]` are
    examined; `chunk` grasps are queried at a time to bound memory. `classify(local, grasp_idx)` gets the gripper-local
    coordinates q = (p − t)ᵀR of the (point, grasp) pairs and the grasp of each, and returns their (body, inner)
    boolean masks.
    """
    n = rotations.shape[0]
    body_count = np.zeros(n, dtype=np.int64)
    inner_count = np.zeros(n, dtype=np.int64)
    for start in range(0, n, chunk):
        sl = slice(start, min(start + chunk, n))
        hit_lists = tree.query_ball_point(translations[sl], radius[sl], return_sorted=False)
        counts = np.fromiter(map(len, hit_lists), dtype=np.int64, count=len(hit_lists))
        if counts.sum() == 0:
            continue
        point_idx = np.concatenate([np.asarray(h, dtype=np.int64) for h in hit_lists if h])
        grasp_idx = np.repeat(np.arange(sl.start, sl.stop), counts)
        local = np.einsum("pi,pij->pj", points[point_idx] - translations[grasp_idx], rotations[grasp_idx])
        body, inner = classify(local, grasp_idx)
        body_count += np.bincount(grasp_idx[body], minlength=n)
        inner_count += np.bincount(grasp_idx[inner], minlength=n)
    return body_count, inner_count


def min_plane_height(
    plane: np.ndarray,
    rotations: np.ndarray,
    translations: np.ndarray,
    widths: np.ndarray,
    depths: np.ndarray,
    gripper: GripperModel = GRASPNET_GRIPPER,
) -> np.ndarray:
    """Lowest signed height of each gripper above a plane (a, b, c, d): height(p) = (a, b, c)·p + d.

    (a, b, c) is normalised here, so any positive multiple describes the same plane; points on the
    object side have positive height.
    """
    plane = np.asarray(plane, dtype=np.float64)
    normal = plane[:3] / np.linalg.norm(plane[:3])
    offset = plane[3] / np.linalg.norm(plane[:3])
    rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    translations = np.asarray(translations, dtype=np.float64).reshape(-1, 3)
    u = np.einsum("gij,i->gj", rotations, normal)  # the plane normal in gripper-local coordinates
    x_lo = -(gripper.depth_base + gripper.finger_width)
    depths = np.broadcast_to(np.asarray(depths, dtype=np.float64), u.shape[:1])
    widths = np.broadcast_to(np.asarray(widths, dtype=np.float64), u.shape[:1])
    # a linear function's minimum over a box is reached at a corner: take the low end per axis.
    x_term = np.minimum(u[:, 0] * x_lo, u[:, 0] * depths)
    y_term = -np.abs(u[:, 1]) * (widths / 2 + gripper.finger_width)
    z_term = -np.abs(u[:, 2]) * gripper.height / 2
    return translations @ normal + offset + x_term + y_term + z_term


def check_plane(
    plane: np.ndarray,
    rotations: np.ndarray,
    translations: np.ndarray,
    widths: np.ndarray,
    depths: np.ndarray,
    gripper: GripperModel = GRASPNET_GRIPPER,
    clearance: float = 0.0,
) -> np.ndarray:
    """(G,) bool: the gripper dips below the plane by more than ``clearance`` metres."""
    return min_plane_height(plane, rotations, translations, widths, depths, gripper) < -clearance


def table_plane_in_camera(cam0_wrt_table: np.ndarray, camera_pose: np.ndarray) -> np.ndarray:
    """The table top z = 0 (table frame, objects at z > 0) as a plane (a, b, c, d) in a camera's frame.

    camera_pose is cam_i w.r.t. cam_0 (GraspNet's camera_poses.npy[i]).
    """
    cam_to_table = np.asarray(cam0_wrt_table, dtype=np.float64) @ np.asarray(camera_pose, dtype=np.float64)
    return cam_to_table[2].copy()
