"""EconomicGrasp's scene-level "economic" labels and GSNet graspness, from object labels + scene collisions.

Inputs follow the GraspNet-1B files: per object, `scores` (Np,V,A,D) min-friction μ (<= 0 invalid), widths
(Np,V,A,D) in metres (the offsets' third channel) and the scene's collision mask (Np,V,A,D) bool.
The arithmetic is done in float32 as upstream does, so the uint8 truncations of score*10 and width*1000
match EconomicGrasp's `generate_economic.py` (e.g. mu = 0.2 can store score 8, not 9).
"""

from __future__ import annotations

import numpy as np

PRUNE_MU = 0.4
VIEW_MU = 0.6
SCENE_GRASPNESS_MU = 0.8
MAX_WIDTH = 0.1


def economic_labels(points: list[np.ndarray], scores: list[np.ndarray], widths: list[np.ndarray],
                    collisions: list[np.ndarray]) -> dict[str, np.ndarray]:
    """The `economic_grasp_label_300views/<scene>_labels.npz` members for one scene (objects in meta order).

    Every step is per label point, so objects are processed one at a time (a real GraspNet scene holds
    ~10 objects x thousands of points x 14400 grasps) and the rows concatenated in object order.
    """
    V = scores[0].shape[1] if len(scores) else 300
    parts = [_object_economic(i, p, s, w, c) for i, (p, s, w, c) in enumerate(zip(points, scores, widths, collisions))]
    parts = [q for q in parts if q["points"].shape[0]]
    if not parts:
        return _empty(V)
    return {k: np.concatenate([q[k] for q in parts]) for k in parts[0]}


def _object_economic(index: int, points, scores, widths, collision) -> dict[str, np.ndarray]:
    mu = np.array(scores, dtype=np.float32, copy=True)
    mu[np.asarray(collision, dtype=bool)] = 0
    mu[mu < 0] = 0
    wid = np.asarray(widths, dtype=np.float32)
    n, V, A, D = mu.shape
    good = ((mu <= PRUNE_MU) & (mu > 0)).reshape(n, -1).any(axis=1)
    pts, mu, wid = np.asarray(points, dtype=np.float32)[good], mu[good], wid[good]
    n = len(pts)
    if n == 0:
        return _empty(V)
    vg = ((mu <= VIEW_MU) & (mu > 0)).sum(axis=(2, 3)).astype(np.float32) / np.float32(A * D)
    lo, hi = vg.min(axis=1, keepdims=True), vg.max(axis=1, keepdims=True)
    vg = (vg - lo) / (hi - lo + np.float32(1e-5))
    score = np.where((mu > 0) & (wid <= MAX_WIDTH), np.float32(1.1) - mu, np.float32(0)).astype(np.float32)
    best_d = score.argmax(axis=-1)  # (n,V,A): best depth per angle
    s_d = np.take_along_axis(score, best_d[..., None], -1)[..., 0]
    w_d = np.take_along_axis(wid, best_d[..., None], -1)[..., 0]
    best_a = s_d.argmax(axis=-1)  # (n,V): best angle per view
    dep = np.take_along_axis(best_d, best_a[..., None], -1)[..., 0]
    sc = np.take_along_axis(s_d, best_a[..., None], -1)[..., 0]
    wd = np.take_along_axis(w_d, best_a[..., None], -1)[..., 0]
    top = np.argsort(-vg, axis=1, kind="stable")  # all views, sorted by view graspness
    g = lambda a: np.take_along_axis(a, top, 1)  # noqa: E731
    return {
        "points": pts,
        "rotations": g(best_a).astype(np.uint8),
        "depth": g(dep).astype(np.uint8),
        "scores": (g(sc) * np.float32(10)).astype(np.uint8),
        "widths": np.clip(g(wd) * np.float32(1000), 0, 255).astype(np.uint8),
        "pointid": np.full(n, index, dtype=np.uint8),
        "vgraspness": vg.astype(np.float32),
        "topview": top.astype(np.uint16),
    }


def _empty(V: int) -> dict[str, np.ndarray]:
    z = np.zeros((0, V), dtype=np.uint8)
    return {"points": np.zeros((0, 3), np.float32), "rotations": z, "depth": z, "scores": z, "widths": z,
            "pointid": np.zeros(0, np.uint8), "vgraspness": np.zeros((0, V), np.float32), "topview": np.zeros((0, V), np.uint16)}


def object_point_graspness(scores: np.ndarray, collision: np.ndarray) -> np.ndarray:
    """(Np,) fraction of the V*A*D grasps with 0 < μ <= 0.8 that are collision-free (GSNet)."""
    ok = (scores > 0) & (scores <= SCENE_GRASPNESS_MU) & ~np.asarray(collision, dtype=bool)
    return ok.reshape(len(scores), -1).sum(axis=1) / float(np.prod(scores.shape[1:]))


def frame_graspness(cloud_masked: np.ndarray, label_points_cam: np.ndarray, label_graspness: np.ndarray) -> np.ndarray:
    """(N,1) per-point graspness: 1-NN label point's value, min-max normalised over the frame."""
    from scipy.spatial import cKDTree

    if len(label_points_cam) == 0:
        return np.zeros((len(cloud_masked), 1), dtype=np.float32)
    _, nn = cKDTree(label_points_cam).query(cloud_masked, k=1)
    g = label_graspness[nn].astype(np.float64)
    lo, hi = g.min(initial=0.0), g.max(initial=0.0)
    g = (g - lo) / (hi - lo) if hi > lo else np.zeros_like(g)
    return g[:, None].astype(np.float32)
