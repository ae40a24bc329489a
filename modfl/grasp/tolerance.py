"""graspnet-baseline's tolerance labels: how far a grasp's centre may move and the grasp still works.

Per object label point p and grid cell g = (view, angle, depth) with a positive grasp (0 < mu <= 0.55): for each
radius r in 0, 1, ..., 50 mm, the share of the object's label points within r of p (p included) that also have a
positive grasp at g; the tolerance is the largest r reached before that share first drops below 0.8 (graspnet-
baseline's `generate_tolerance_label.py` parameters: mu_thresh 0.55, pos_ratio_thresh 0.8, radii 0..0.05 m in 1 mm
steps). Non-positive grasps get 0. The file is `tolerance/%03d_tolerance.npy`, (Np, 300, 12, 4) float32, rows in
`grasp_label/%03d_labels.npz` point order (upstream keeps the folder next to its loader; modfl keeps it in the root).
"""

from __future__ import annotations

import numpy as np

MU_THRESH = 0.55
POS_RATIO_THRESH = 0.8
RADII = np.arange(51) * 0.001


def object_tolerance(points: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """(Np, 3) label points and (Np, V, A, D) mu -> (Np, V, A, D) float32 tolerance in metres."""
    n = points.shape[0]
    grid = scores.shape[1:]
    pos = ((scores > 0) & (scores <= MU_THRESH)).reshape(n, -1)
    out = np.zeros(pos.shape, dtype=np.float32)
    if n == 0:
        return out.reshape(scores.shape)
    p64 = points.astype(np.float64)
    dists = np.sqrt(((p64[:, None, :] - p64[None, :, :]) ** 2).sum(-1))
    for i in range(n):
        order = np.argsort(dists[i], kind="stable")
        # neighbours within each radius (the point itself at distance 0 always counts)
        within = np.searchsorted(dists[i][order], RADII + 1e-12, side="right")      # (R,)
        within = np.maximum(within, 1)
        cum = np.cumsum(pos[order], axis=0, dtype=np.int32)                          # (Np, G)
        ratio = cum[within - 1] / within[:, None]                                    # (R, G)
        reached = np.cumprod(ratio >= POS_RATIO_THRESH, axis=0).sum(axis=0)         # radii before the first failure
        out[i] = np.where(pos[i] & (reached > 0), RADII[np.maximum(reached - 1, 0)], 0.0)
    return out.reshape(scores.shape)
