"""Grasp labels on GraspNet's grid: object-level antipodal μ and width, gripper collision, graspness.

Grid: 300 Fibonacci views (approach = -view) x 12 in-plane angles (a*pi/12) x 4 depths (1..4 cm), with
rotations from `modfl.grasp.geometry` and the box gripper of `modfl.grasp.gripper`.

Object-level labels (scene-independent, cached per library object as GraspNet does): for every label
point p and (view, angle, depth) the jaws' closing line runs through the fingertip-level centre
c = p + depth * approach along the closing axis y. Two rays start outside the gripper opening at
c +- (max_width/2 + 5 mm) y and travel inwards; the grasp is valid when both hit a *front* face (each jaw
starts outside the object). With contacts p1, p2 and surface normals, mu_min = tan(max cone angle) is
graspnetAPI's two-contact force-closure test solved for mu (`forceclosure.cone_angles`). The gripper
closes symmetrically about p, so width = 2 * max(|c - p_i|) + 1 cm, valid only if <= max_width.
μ is stored rounded up to GraspNet's 0.1 steps (an upper bound, so no grasp gets a better score than
its geometry allows); invalid grasps hold -1.
"""

from __future__ import annotations

import numpy as np

from modfl.grasp.forceclosure import cone_angles
from modfl.grasp.geometry import ANGLE_BINS, DEPTH_BINS, NUM_ANGLES, NUM_DEPTHS, NUM_VIEWS, generate_views, viewpoint_params_to_matrix
from modfl.grasp.gripper import GRASPNET_GRIPPER, GripperModel, classify_local_points

JAW_START_MARGIN = 0.005
WIDTH_MARGIN = 0.01
MU_STEP = 0.1
MU_MAX = 1.2


def grasp_rotations(num_views: int = NUM_VIEWS) -> np.ndarray:
    """(V, A, 3, 3) template rotations: columns (approach, closing axis, height axis)."""
    views = generate_views(num_views)
    towards = np.broadcast_to(-views[:, None, :], (num_views, NUM_ANGLES, 3))
    angles = np.broadcast_to(ANGLE_BINS[None, :], (num_views, NUM_ANGLES))
    return viewpoint_params_to_matrix(towards, angles)


def quantize_mu(mu: np.ndarray) -> np.ndarray:
    """Round μ up to 0.1 steps (min 0.1); anything above MU_MAX or non-finite becomes -1."""
    q = np.ceil(np.round(mu / MU_STEP, 6)) * MU_STEP
    q = np.maximum(q, MU_STEP)
    return np.where(np.isfinite(mu) & (q <= MU_MAX + 1e-9), q, -1.0)


def antipodal_labels(
    scene,
    points: np.ndarray,
    rotations: np.ndarray | None = None,
    gripper: GripperModel = GRASPNET_GRIPPER,
    chunk_points: int = 8,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """μ_min (continuous), quantised μ and width for every (point, view, angle, depth).

    scene: an open3d RaycastingScene holding the object mesh (object frame); points: (P,3) on its surface.
    Returns three (P, V, A, D) float32 arrays: mu_exact (inf = invalid), mu (-1 = invalid), width (0 = invalid).
    """
    import open3d as o3d

    rot = grasp_rotations() if rotations is None else rotations
    V, A = rot.shape[:2]
    approach = rot[:, 0, :, 0]  # (V,3): the approach depends on the view only
    axis = rot[..., 1]  # (V,A,3)
    half = gripper.max_width / 2 + JAW_START_MARGIN
    P = len(points)
    mu_exact = np.full((P, V, A, NUM_DEPTHS), np.inf, dtype=np.float32)
    width = np.zeros((P, V, A, NUM_DEPTHS), dtype=np.float32)
    for s in range(0, P, chunk_points):
        p = points[s:s + chunk_points]
        n = len(p)
        centers = p[:, None, None, None, :] + DEPTH_BINS[None, None, None, :, None] * approach[None, :, None, None, :]
        centers = np.broadcast_to(centers, (n, V, A, NUM_DEPTHS, 3))
        ax = np.broadcast_to(axis[None, :, :, None, :], (n, V, A, NUM_DEPTHS, 3))
        # jaw 0 on the +axis side moving -axis, jaw 1 mirrored
        origins = np.stack([centers + half * ax, centers - half * ax], axis=-2)
        dirs = np.stack([-ax, ax], axis=-2)
        rays = np.concatenate([origins, dirs], axis=-1).reshape(-1, 6).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy().reshape(n, V, A, NUM_DEPTHS, 2)
        nrm = hit["primitive_normals"].numpy().reshape(n, V, A, NUM_DEPTHS, 2, 3)
        front = np.einsum("...k,...k->...", nrm, dirs) < 0
        ok = np.isfinite(t).all(-1) & (t < 2 * half).all(-1) & front.all(-1)
        if not ok.any():
            continue
        sel = np.nonzero(ok)
        tt = t[sel].astype(np.float64)
        o = origins[sel]
        d = dirs[sel]
        contacts = o + tt[..., None] * d  # (G,2,3)
        ang = cone_angles(contacts, nrm[sel].astype(np.float64)).max(axis=1)
        c = centers[sel]
        w = 2 * np.linalg.norm(contacts - c[:, None, :], axis=-1).max(axis=1) + WIDTH_MARGIN
        good = np.isfinite(ang) & (w <= gripper.max_width)
        idx = tuple(x[good] + (s if k == 0 else 0) for k, x in enumerate(sel))
        mu_exact[idx] = np.tan(ang[good])
        width[idx] = w[good]
    mu = quantize_mu(mu_exact.astype(np.float64)).astype(np.float32)
    width = np.where(mu > 0, width, 0.0).astype(np.float32)
    return mu_exact, mu, width


def gripper_collisions(
    points: np.ndarray,
    rotations: np.ndarray,
    candidates: np.ndarray,
    widths: np.ndarray,
    cloud: np.ndarray,
    table_height: float | None = None,
    gripper: GripperModel = GRASPNET_GRIPPER,
) -> np.ndarray:
    """(P,V,A,D) bool: the gripper of a candidate grasp hits `cloud` or (optionally) the table z = table_height.

    points (P,3) grasp points, rotations (P,V,A,3,3) or (V,A,3,3) grasp rotations, both in the frame of
    `cloud` (K,3) (the table frame when `table_height` is given: z up). Only `candidates` (P,V,A,D) bool are
    checked; the rest come back False. The table test is analytic (`gripper.min_plane_height`'s corner
    argument); the point test crops the cloud to the gripper's reach around each grasp point and, per
    point, tests only (grasp, cloud point) pairs inside the gripper's height slab.
    """
    from scipy.spatial import cKDTree

    P, V, A, D = candidates.shape
    out = np.zeros(candidates.shape, dtype=bool)
    per_point_rot = rotations.ndim == 5
    tree = cKDTree(cloud) if len(cloud) else None
    reach = float(gripper.reach(np.array(gripper.max_width), np.array(DEPTH_BINS[-1])))
    x_lo = -(gripper.depth_base + gripper.finger_width)
    for i in range(P):
        cand = candidates[i]
        if not cand.any():
            continue
        R = rotations[i] if per_point_rot else rotations
        flat_cand = cand.reshape(-1, D)
        va = np.nonzero(flat_cand.any(-1))[0]
        Rva = R.reshape(-1, 3, 3)[va]  # (G,3,3)
        wva = widths[i].reshape(-1, D)[va]  # (G,D)
        hit = np.zeros((len(va), D), dtype=bool)
        if table_height is not None:
            # lowest point of the gripper box: corner argument along the table normal (z)
            u = Rva[:, 2, :]  # the table normal in gripper-local axes
            low = (points[i, 2] - table_height + np.minimum(u[:, None, 0] * x_lo, u[:, None, 0] * DEPTH_BINS[None, :])
                   - np.abs(u[:, None, 1]) * (wva / 2 + gripper.finger_width) - np.abs(u[:, None, 2]) * gripper.height / 2)
            hit |= low < 0
        if tree is not None:
            todo = np.nonzero((flat_cand[va] & ~hit).any(-1))[0]  # rotations with a grasp still undecided
            near = tree.query_ball_point(points[i], reach) if todo.size else []
            if len(near):
                hit |= _cloud_hits(cloud[near] - points[i], Rva, wva, todo, gripper)
        flat = out[i].reshape(-1, D)
        flat[va] = hit
        out[i] = flat.reshape(V, A, D)
    return out & candidates


def _cloud_hits(diff: np.ndarray, Rva: np.ndarray, wva: np.ndarray, todo: np.ndarray,
                gripper: GripperModel) -> np.ndarray:
    """(G, D) bool: the grippers of rotations `todo` of `Rva` (G,3,3) with widths `wva` (G,D), at each depth bin,
    hold one of the points `diff` (K,3) (relative to the grasp point) in their body."""
    G, D = wva.shape
    x_lo = -(gripper.depth_base + gripper.finger_width)
    hit = np.zeros((G, D), dtype=bool)
    Rt = Rva[todo]
    # height slab first: one matmul, and it rejects most (rotation, point) pairs
    qz = diff @ Rt[:, :, 2].T  # (K,G')
    k_idx, g_idx = np.nonzero(np.abs(qz) < gripper.height / 2)
    if k_idx.size:
        d_sel = diff[k_idx]
        qx = np.einsum("ni,ni->n", d_sel, Rt[g_idx, :, 0])
        qy = np.einsum("ni,ni->n", d_sel, Rt[g_idx, :, 1])
        keep = (qx > x_lo) & (qx < DEPTH_BINS[-1]) & (np.abs(qy) < gripper.max_width / 2 + gripper.finger_width)
        if keep.any():
            loc = np.stack([qx[keep], qy[keep], qz[k_idx[keep], g_idx[keep]]], axis=-1)
            gk = todo[g_idx[keep]]
            body, _ = classify_local_points(loc[:, None, :], wva[gk], DEPTH_BINS[None, :], gripper)
            flat_idx = (gk[:, None] * D + np.arange(D)[None, :])[body]
            hit |= (np.bincount(flat_idx, minlength=G * D) > 0).reshape(G, D)
    return hit
