"""Greedy grasp non-maximum suppression (graspnetAPI's ``GraspGroup.nms``, the grasp_nms package).

Grasps are visited in descending score; a kept grasp i suppresses every lower-ranked grasp j with
‖t_i − t_j‖ < translation_thresh **and** acos((tr(R_i R_jᵀ) − 1)/2) < rotation_thresh (both strict,
no gripper-symmetry handling). Candidate pairs come from a KD-tree radius query, so memory and time
scale with the number of nearby pairs instead of N².
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from modfl.grasp.geometry import COL_SCORE, COLS_ROTATION, COLS_TRANSLATION

DEFAULT_TRANSLATION_THRESH = 0.03
DEFAULT_ROTATION_THRESH = np.pi / 6


def grasp_nms(
    grasps: np.ndarray,
    translation_thresh: float = DEFAULT_TRANSLATION_THRESH,
    rotation_thresh: float = DEFAULT_ROTATION_THRESH,
) -> np.ndarray:
    """Indices of the kept rows of an (N, 17) grasp array, in descending score (stable on ties)."""
    grasps = np.asarray(grasps)
    n = grasps.shape[0]
    order = np.argsort(-grasps[:, COL_SCORE], kind="stable")
    if n <= 1:
        return order
    trans = grasps[order, COLS_TRANSLATION].astype(np.float64)
    rots = grasps[order, COLS_ROTATION].astype(np.float64)  # flattened rows: tr(A Bᵀ) = Σ A∘B
    pairs = cKDTree(trans).query_pairs(translation_thresh, output_type="ndarray")
    if len(pairs) == 0:
        return order
    pairs.sort(axis=1)  # (higher-ranked, lower-ranked) in sorted order
    i, j = pairs[:, 0], pairs[:, 1]
    close = np.linalg.norm(trans[i] - trans[j], axis=1) < translation_thresh
    trace = np.einsum("pk,pk->p", rots[i], rots[j])
    similar = np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0)) < rotation_thresh
    i, j = i[close & similar], j[close & similar]
    if len(i) == 0:
        return order
    by_i = np.argsort(i, kind="stable")
    i, j = i[by_i], j[by_i]
    starts = np.searchsorted(i, np.arange(n + 1))
    suppressed = np.zeros(n, dtype=bool)
    kept = np.zeros(n, dtype=bool)
    # The greedy pass is inherently sequential, but it only visits grasps that have neighbours.
    has_neighbours = np.flatnonzero(starts[1:] > starts[:-1])
    kept[:] = True
    for a in has_neighbours:
        if suppressed[a]:
            continue
        suppressed[j[starts[a] : starts[a + 1]]] = True
    kept &= ~suppressed
    return order[kept]
