"""GraspNet grasp geometry: template views, view/angle rotations and the 17-float grasp row.

Conventions (GraspNet-1Billion / graspnet-baseline / graspnetAPI):

* A grasp frame has its x axis along the *approach* direction (from the gripper palm towards the
  object), its y axis along the jaw-closing direction and z = x × y (the finger "height" axis).
* The 300 template views lie on a Fibonacci sphere; the approach vector of view v is ``-views[v]``.
* A rotation is built from an approach vector and an in-plane angle about that vector:
  ``R = [x y z] · Rx(angle)`` with ``x = approach/|approach|``, ``y = normalise(-a_y, a_x, 0)``
  (or ``(0, 1, 0)`` when the approach is parallel to the camera z axis) and ``z = x × y``.
* A grasp row has 17 floats ``[score, width, height, depth, R (9, row-major), t (3), object_id]``;
  ``t`` is the grasp point (the centre of the line between the fingertips is ``t + depth · R[:, 0]``).

Everything here is vectorised over leading batch dimensions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from modfl.errors import UserError

GRASP_ARRAY_WIDTH = 17
COL_SCORE = 0
COL_WIDTH = 1
COL_HEIGHT = 2
COL_DEPTH = 3
COLS_ROTATION = slice(4, 13)
COLS_TRANSLATION = slice(13, 16)
COL_OBJECT_ID = 16

NUM_VIEWS = 300
NUM_ANGLES = 12
NUM_DEPTHS = 4
# angle class a means a·π/12 and depth class d means (d+1)·1 cm, as in graspnet-baseline.
ANGLE_BINS = np.arange(NUM_ANGLES) * np.pi / NUM_ANGLES
DEPTH_BINS = (np.arange(NUM_DEPTHS) + 1) * 0.01
GOLDEN_PHI = (np.sqrt(5.0) - 1.0) / 2.0


class GraspArrayError(UserError):
    """A grasp array does not follow the 17-float GraspNet row layout or holds invalid values."""


def generate_views(num_views: int = NUM_VIEWS, phi: float = GOLDEN_PHI, radius: float = 1.0) -> np.ndarray:
    """GraspNet's template view directions on a Fibonacci sphere, shape (num_views, 3).

    ``z_i = (2i+1)/N - 1``, ``x_i = sqrt(1-z_i²)·cos(2π i φ)``, ``y_i = sqrt(1-z_i²)·sin(2π i φ)``.
    The approach vector of view i is ``-views[i]``.
    """
    i = np.arange(num_views, dtype=np.float64)
    z = (2.0 * i + 1.0) / num_views - 1.0
    r_xy = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    x = r_xy * np.cos(2.0 * np.pi * i * phi)
    y = r_xy * np.sin(2.0 * np.pi * i * phi)
    return radius * np.stack([x, y, z], axis=-1)


def viewpoint_params_to_matrix(towards: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rotation matrices from approach vectors and in-plane angles (GraspNet's convention).

    towards: (..., 3) approach vectors (need not be unit length, must be non-zero).
    angle: (...) or scalar, radians, rotation about the approach axis.
    Returns (..., 3, 3) float64 with columns (approach, closing axis, height axis).
    """
    towards = np.asarray(towards, dtype=np.float64)
    angle = np.broadcast_to(np.asarray(angle, dtype=np.float64), towards.shape[:-1])
    norm = np.linalg.norm(towards, axis=-1, keepdims=True)
    if np.any(norm == 0):
        raise GraspArrayError("approach vector of length 0; every approach needs a direction")
    axis_x = towards / norm
    axis_y = np.stack([-axis_x[..., 1], axis_x[..., 0], np.zeros_like(axis_x[..., 0])], axis=-1)
    y_norm = np.linalg.norm(axis_y, axis=-1, keepdims=True)
    # approach parallel to camera z: the closing axis is undefined, GraspNet picks +y.
    degenerate = y_norm[..., 0] == 0
    axis_y = np.where(degenerate[..., None], np.array([0.0, 1.0, 0.0]), axis_y / np.where(y_norm == 0, 1.0, y_norm))
    axis_z = np.cross(axis_x, axis_y)
    base = np.stack([axis_x, axis_y, axis_z], axis=-1)
    return base @ rotation_about_x(angle)


def rotation_about_x(angle: np.ndarray | float) -> np.ndarray:
    """Rx(angle), shape (..., 3, 3)."""
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    one, zero = np.ones_like(c), np.zeros_like(c)
    return np.stack(
        [np.stack([one, zero, zero], -1), np.stack([zero, c, -s], -1), np.stack([zero, s, c], -1)], axis=-2
    )


def matrix_to_viewpoint_params(rotations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`viewpoint_params_to_matrix`: (approach (..., 3), angle (...) in (-π, π])."""
    rotations = np.asarray(rotations, dtype=np.float64)
    approach = rotations[..., :, 0]
    base = viewpoint_params_to_matrix(approach, 0.0)
    in_plane = np.swapaxes(base, -1, -2) @ rotations
    angle = np.arctan2(in_plane[..., 2, 1], in_plane[..., 1, 1])
    return approach, angle


def viewpoint_params_to_matrix_torch(towards, angle):
    """Torch twin of :func:`viewpoint_params_to_matrix` (differentiable, any device/dtype).

    It is the models' own rotation (`modfl.models.geometry.viewpoint_to_matrix`, which imports torch only), so the
    task and the networks share one implementation."""
    from modfl.models.geometry import viewpoint_to_matrix

    return viewpoint_to_matrix(towards, angle)


def rotation_angle_between(rot_a: np.ndarray, rot_b: np.ndarray) -> np.ndarray:
    """Geodesic angle (radians) between rotations, broadcast over leading dims: acos((tr(A Bᵀ) − 1)/2)."""
    trace = np.sum(np.asarray(rot_a) * np.asarray(rot_b), axis=(-2, -1))
    return np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0))


@dataclass(frozen=True)
class GraspFields:
    """Column views of an (N, 17) grasp array (no copies except ``rotation``'s reshape view)."""

    score: np.ndarray
    width: np.ndarray
    height: np.ndarray
    depth: np.ndarray
    rotation: np.ndarray  # (N, 3, 3)
    translation: np.ndarray  # (N, 3)
    object_id: np.ndarray


def split_grasp_array(grasps: np.ndarray) -> GraspFields:
    """Named column views of an (N, 17) array."""
    g = np.asarray(grasps)
    return GraspFields(
        score=g[:, COL_SCORE],
        width=g[:, COL_WIDTH],
        height=g[:, COL_HEIGHT],
        depth=g[:, COL_DEPTH],
        rotation=g[:, COLS_ROTATION].reshape(-1, 3, 3),
        translation=g[:, COLS_TRANSLATION],
        object_id=g[:, COL_OBJECT_ID],
    )


def make_grasp_array(
    scores,
    widths,
    depths,
    rotations,
    translations,
    heights=0.02,
    object_ids=-1,
    dtype=np.float64,
) -> np.ndarray:
    """Pack per-grasp fields into the (N, 17) GraspNet layout; scalars broadcast over N."""
    rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    n = rotations.shape[0]
    out = np.empty((n, GRASP_ARRAY_WIDTH), dtype=dtype)
    out[:, COL_SCORE] = np.broadcast_to(scores, (n,))
    out[:, COL_WIDTH] = np.broadcast_to(widths, (n,))
    out[:, COL_HEIGHT] = np.broadcast_to(heights, (n,))
    out[:, COL_DEPTH] = np.broadcast_to(depths, (n,))
    out[:, COLS_ROTATION] = rotations.reshape(n, 9)
    out[:, COLS_TRANSLATION] = np.broadcast_to(np.asarray(translations, dtype=np.float64), (n, 3))
    out[:, COL_OBJECT_ID] = np.broadcast_to(object_ids, (n,))
    return out


def transform_grasp_array(grasps: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Grasps moved by a rigid 4×4 transform (e.g. camera → object frame with inv(pose))."""
    g = np.array(grasps, dtype=np.float64, copy=True)
    f = split_grasp_array(g)
    rot_t, trans_t = transform[:3, :3], transform[:3, 3]
    g[:, COLS_ROTATION] = (rot_t @ f.rotation).reshape(-1, 9)
    g[:, COLS_TRANSLATION] = f.translation @ rot_t.T + trans_t
    return g


def validate_grasp_array(grasps, source: str = "grasps", ortho_tol: float = 1e-3) -> np.ndarray:
    """Check an (N, 17) grasp array and return it as float64.

    Raises :class:`GraspArrayError` (one line, naming ``source`` and the first bad row) for a wrong
    shape, non-finite values, rotations that are not orthonormal within ``ortho_tol`` or are reflections
    (det < 0), and negative depths. Negative widths are *not* an error here: the evaluator clips widths
    to [0, max_width] exactly as graspnetAPI does.
    """
    g = np.asarray(grasps)
    if g.ndim != 2 or g.shape[1] != GRASP_ARRAY_WIDTH:
        raise GraspArrayError(
            f"{source}: grasp array has shape {g.shape}, expected (N, {GRASP_ARRAY_WIDTH}) "
            "[score, width, height, depth, R(9, row-major), t(3), object_id]; write GraspNet 17-float rows"
        )
    if not np.issubdtype(g.dtype, np.number) or np.issubdtype(g.dtype, np.complexfloating):
        raise GraspArrayError(f"{source}: grasp array has dtype {g.dtype}, expected a real float array")
    g = g.astype(np.float64, copy=False)
    if g.shape[0] == 0:
        return g
    finite = np.isfinite(g)
    if not finite.all():
        row, col = np.argwhere(~finite)[0]
        raise GraspArrayError(
            f"{source}: row {row} column {col} ({_column_name(col)}) is {g[row, col]}; grasps must be finite"
        )
    rot = g[:, COLS_ROTATION].reshape(-1, 3, 3)
    err = np.abs(np.swapaxes(rot, 1, 2) @ rot - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero(err > ortho_tol)
    if bad.size:
        raise GraspArrayError(
            f"{source}: row {bad[0]} rotation is not orthonormal (max |RᵀR−I| = {err[bad[0]]:.3g} > {ortho_tol}); "
            f"{bad.size} row(s) affected; store proper rotation matrices in columns 4..12"
        )
    det = np.linalg.det(rot)
    bad = np.flatnonzero(det < 0)
    if bad.size:
        raise GraspArrayError(
            f"{source}: row {bad[0]} rotation is a reflection (det = {det[bad[0]]:.3g}); "
            "columns must be (approach, closing axis, approach × closing)"
        )
    bad = np.flatnonzero(g[:, COL_DEPTH] < 0)
    if bad.size:
        raise GraspArrayError(f"{source}: row {bad[0]} has negative depth {g[bad[0], COL_DEPTH]}; depths are ≥ 0 m")
    return g


def _column_name(col: int) -> str:
    names = ["score", "width", "height", "depth"] + [f"R{r}{c}" for r in range(3) for c in range(3)]
    names += ["tx", "ty", "tz", "object_id"]
    return names[col]
