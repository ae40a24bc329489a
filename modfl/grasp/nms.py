"""Greedy grasp non-maximum suppression (graspnetAPI's ``GraspGroup.nms``, the grasp_nms package).

Grasps are visited in descending score; a kept grasp i suppresses every lower-ranked grasp j with
‖t_i − t_j‖ < translation_thresh **and** acos((tr(R_i R_jᵀ) − 1)/2) < rotation_thresh (both strict,
no gripper-symmetry handling). Candidate pairs come from a KD-tree radius query, so memory and time
scale with the number of nearby pairs instead of N².

Memory is O(N·k): the nearby pairs are counted first (a dual-tree count, no pairs held); when there are more than
k = PAIRS_PER_GRASP per grasp on average (a dump of many duplicate or clustered grasps, where the pairs grow as N²:
2 M duplicates would need ~10^12 of them) the greedy pass queries the neighbours of each grasp it keeps instead, so it
holds one neighbour list at a time and never looks at a grasp that is already suppressed.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from modfl.grasp.geometry import COL_SCORE, COLS_ROTATION, COLS_TRANSLATION

DEFAULT_TRANSLATION_THRESH = 0.03
DEFAULT_ROTATION_THRESH = np.pi / 6
PAIRS_PER_GRASP = 16     # above this mean number of nearby pairs per grasp, keep-and-query instead of all pairs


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
    tree = cKDTree(trans)
    # ordered pairs within the radius, each point with itself included: n + 2 * (unordered pairs)
    n_pairs = (int(tree.count_neighbors(tree, translation_thresh)) - n) // 2
    if n_pairs > PAIRS_PER_GRASP * n:
        return order[_greedy_by_query(tree, trans, rots, translation_thresh, rotation_thresh)]
    pairs = tree.query_pairs(translation_thresh, output_type="ndarray")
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


def _similar(rots: np.ndarray, a: int, js: np.ndarray, rotation_thresh: float) -> np.ndarray:
    trace = rots[js] @ rots[a]
    return np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0)) < rotation_thresh


def _greedy_by_query(tree: cKDTree, trans: np.ndarray, rots: np.ndarray, translation_thresh: float,
                     rotation_thresh: float) -> np.ndarray:
    """Kept mask of the same greedy pass, for rank-ordered rows, holding one neighbour list at a time."""
    n = trans.shape[0]
    suppressed = np.zeros(n, dtype=bool)
    # no per-grasp neighbour counts first: on a cluster of duplicates the tree has one huge leaf, and any per-point
    # query over all points is then N² work; here each kept grasp is queried once and suppressed ones never
    for a in range(n):
        if suppressed[a]:
            continue
        js = np.asarray(tree.query_ball_point(trans[a], translation_thresh, return_sorted=False), dtype=np.int64)
        js = js[(js > a)]
        js = js[~suppressed[js]]
        if len(js) == 0:
            continue
        # strict, as the pair path: the ball query includes points at exactly the threshold
        close = np.linalg.norm(trans[js] - trans[a], axis=1) < translation_thresh
        js = js[close]
        suppressed[js[_similar(rots, a, js, rotation_thresh)]] = True
    return ~suppressed
