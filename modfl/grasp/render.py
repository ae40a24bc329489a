"""A headless picture of a frame's cloud with gripper outlines, as the camera sees it (matplotlib, Agg canvas).

Points and grippers are projected through the intrinsics when the frame came from a depth image, else through a
unit pinhole (x/z, y/z). A gripper is drawn as GraspNet's U (two fingers from its base to the grasp depth, the
base plate between them) plus a short stem along the approach, in the grasp's finger plane; the best grasp is
drawn last and brightest. No pyplot: the figure and its canvas are local objects, so nothing global changes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from modfl.grasp.geometry import COL_DEPTH, COL_WIDTH, COLS_ROTATION, COLS_TRANSLATION
from modfl.grasp.gripper import GRASPNET_GRIPPER, GripperModel

STEM = 0.04  # metres of approach stem behind the base plate


def gripper_outline(grasps: np.ndarray, gripper: GripperModel = GRASPNET_GRIPPER) -> np.ndarray:
    """(G, 6, 3) camera-frame polyline vertices per grasp: fingertip, base, base, fingertip, then the stem."""
    g = np.asarray(grasps, dtype=np.float64)
    n = len(g)
    w, d = g[:, COL_WIDTH] / 2, g[:, COL_DEPTH]
    base = -np.full(n, gripper.depth_base)
    zero = np.zeros(n)
    local = np.stack([
        np.stack([d, -w, zero], -1), np.stack([base, -w, zero], -1), np.stack([base, w, zero], -1),
        np.stack([d, w, zero], -1), np.stack([base, zero, zero], -1), np.stack([base - STEM, zero, zero], -1),
    ], axis=1)  # (G, 6, 3), gripper-local (x approach, y closing, z height)
    rot = g[:, COLS_ROTATION].reshape(n, 3, 3)
    return np.einsum("gij,gvj->gvi", rot, local) + g[:, None, COLS_TRANSLATION]


def _project(points: np.ndarray, K: np.ndarray | None) -> np.ndarray:
    z = np.where(points[..., 2] > 1e-6, points[..., 2], np.nan)
    u, v = points[..., 0] / z, points[..., 1] / z
    if K is None:
        return np.stack([u, v], -1)
    return np.stack([K[0, 0] * u + K[0, 2], K[1, 1] * v + K[1, 2]], -1)


def render_grasps(path: Path, points: np.ndarray, grasps: np.ndarray, intrinsics: np.ndarray | None = None,
                  max_grasps: int = 20, title: str = "", max_points: int = 50000) -> Path:
    """Write a PNG of the cloud (coloured by depth) and the best ``max_grasps`` grasps (rows in descending score)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure

    pts = np.asarray(points, dtype=np.float64)
    if len(pts) > max_points:  # an even stride keeps the picture's look and its cost bounded
        pts = pts[:: int(np.ceil(len(pts) / max_points))]
    uv = _project(pts, intrinsics)
    fig = Figure(figsize=(8, 6), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    size = float(np.clip(20000.0 / max(1, len(pts)), 0.5, 6.0))  # sparse clouds get bigger dots
    ax.scatter(uv[:, 0], uv[:, 1], c=pts[:, 2], s=size, cmap="viridis", linewidths=0)
    shown = np.asarray(grasps)[:max_grasps]
    if len(shown):
        outline = _project(gripper_outline(shown), intrinsics)  # (G, 6, 2)
        segments = []
        for o in outline[::-1]:  # the best grasp last, on top
            segments += [o[0:4], o[4:6]]
        ranks = np.repeat(np.arange(len(shown))[::-1], 2)
        colours = [(1.0, 0.15 + 0.7 * r / max(1, len(shown)), 0.1, 1.0 - 0.6 * r / max(1, len(shown))) for r in ranks]
        ax.add_collection(LineCollection(segments, colors=colours, linewidths=1.5))
    ax.set_aspect("equal")
    ax.invert_yaxis()  # image rows grow downwards (camera y points down)
    ax.set_xlabel("u (px)" if intrinsics is not None else "x/z")
    ax.set_ylabel("v (px)" if intrinsics is not None else "y/z")
    ax.set_title(title or f"{len(shown)} best grasps of {len(grasps)}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path
