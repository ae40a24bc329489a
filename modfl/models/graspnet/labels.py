"""Training labels of graspnet-baseline (upstream `process_grasp_labels` + `match_grasp_view_and_label`), computed
without the dense per-seed label tensors.

Upstream builds, per batch, (B, Ns, V, A, D) scores, (B, Ns, V, A, D, 3) offsets, (B, Ns, V, A, D) tolerances and
(B, Ns, V, 3, 3) view rotations (about 354 MB for the offsets alone at Ns=1024, V=300), and then only reads (a) the
per-view maximum score and (b) everything at one view per seed, the predicted top view. Both are gathered here
straight from the per-object labels:

- view re-indexing: camera view v of object o is object view perm_o[v] (1-NN of template v among the object's
  rotated templates), so label[seed, v] = label_o[p(seed), perm_o[v]];
- scores: s = log(u_max / mu) where mu > 0 and width <= 0.1, else 0, u_max the largest mu the batch's seeds are
  matched to. As log is decreasing, the view label max_{a,d} s equals log(u_max / min valid mu), so only the (Np, V)
  minimum valid mu per object point is needed;
- at the top view t: the (A, D) mu, widths and tolerances of label_o[p, perm_o[t]] and the rotation
  R_pose R(-view_o[perm_o[t]], 0).

Peak extra memory is O(Ns*V + Ns*A*D) per scene instead of O(Ns*V*A*D*3).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import torch

from modfl.models.geometry import viewpoint_to_matrix
from modfl.models.ops import knn

GRASP_MAX_WIDTH = 0.1


@dataclass
class GraspTargets:
    grasp_point: torch.Tensor   # (B, Ns, 3) matched label point, camera frame (the crop centre in training)
    view_label: torch.Tensor    # (B, Ns, V) max over (angle, depth) of the score label, camera-view order
    view_rot: torch.Tensor      # (B, Ns, 3, 3) rotation of the predicted top view (label side)
    score: torch.Tensor         # (B, Ns, A, D) score label log(u_max / mu) at the top view, 0 = no grasp
    width: torch.Tensor         # (B, Ns, A, D) width label (m) at the top view
    tolerance: torch.Tensor     # (B, Ns, A, D) tolerance label (m) at the top view


def _as(x, device, dtype=None) -> torch.Tensor:
    t = torch.as_tensor(x)
    return t.to(device=device, dtype=dtype) if dtype is not None else t.to(device)


def process_grasp_labels(seed_xyz: torch.Tensor, top_view: torch.Tensor, batch: Mapping[str, Any],
                         template_views: torch.Tensor, num_angle: int, num_depth: int) -> GraspTargets:
    """Targets for the seeds `seed_xyz` (B, Ns, 3) whose predicted top view indices are `top_view` (B, Ns)."""
    device, dtype = seed_xyz.device, seed_xyz.dtype
    b, ns, _ = seed_xyz.shape
    v = template_views.shape[0]
    tv = template_views.to(device=device, dtype=dtype)
    base_rot = viewpoint_to_matrix(-tv, torch.zeros(v, device=device, dtype=dtype))     # (V, 3, 3)
    points = seed_xyz.detach().clone()
    rot = base_rot[top_view]                                                            # fallback: own view
    min_mu = torch.full((b, ns, v), float("inf"), device=device, dtype=dtype)
    mu_top = torch.zeros((b, ns, num_angle, num_depth), device=device, dtype=dtype)
    width_top = torch.zeros_like(mu_top)
    tol_top = torch.zeros_like(mu_top)
    u_max = torch.zeros((), device=device, dtype=dtype)
    out = _Targets(points, rot, min_mu, mu_top, width_top, tol_top)
    for i in range(b):
        u_max = _scene_targets(out, i, seed_xyz[i], top_view[i], batch, tv, base_rot, u_max)
    has = torch.isfinite(min_mu)
    safe_min = torch.where(has, min_mu, torch.ones_like(min_mu))
    if float(u_max) > 0:
        view_label = torch.where(has, torch.log(u_max / safe_min), torch.zeros_like(min_mu))
        pos = mu_top > 0
        score = torch.where(pos, torch.log(u_max / torch.where(pos, mu_top, torch.ones_like(mu_top))),
                            torch.zeros_like(mu_top))
    else:
        view_label = torch.zeros_like(min_mu)
        score = torch.zeros_like(mu_top)
    return GraspTargets(points, view_label, rot, score, width_top, tol_top)


@dataclass
class _Targets:
    """The per-seed label tensors `process_grasp_labels` fills in scene by scene."""
    points: torch.Tensor        # (B, Ns, 3)
    rot: torch.Tensor           # (B, Ns, 3, 3)
    min_mu: torch.Tensor        # (B, Ns, V)
    mu_top: torch.Tensor        # (B, Ns, A, D)
    width_top: torch.Tensor
    tol_top: torch.Tensor


def _scene_targets(out: _Targets, i: int, seeds: torch.Tensor, top_view: torch.Tensor, batch: Mapping[str, Any],
                   tv: torch.Tensor, base_rot: torch.Tensor, u_max: torch.Tensor) -> torch.Tensor:
    """Fill scene i's rows of `out` from its objects' labels; returns the running maximum mu (u_max)."""
    device, dtype = seeds.device, seeds.dtype
    poses = batch["object_poses_list"][i]
    if len(poses) == 0:
        return u_max  # no labelled object: every seed is background (objectness 0), its labels stay 0
    cams, perms, owners, locals_ = [], [], [], []
    for o, pose in enumerate(poses):
        pose = _as(pose, device, dtype)
        r, t = pose[:, :3], pose[:, 3]
        pts = _as(batch["grasp_points_list"][i][o], device, dtype)
        cams.append(pts @ r.T + t)
        # camera view v is the object view whose rotated direction is nearest to template v
        perms.append(knn(tv @ r.T, tv, 1)[:, 0])
        owners.append(torch.full((pts.shape[0],), o, dtype=torch.long, device=device))
        locals_.append(torch.arange(pts.shape[0], device=device))
    merged = torch.cat(cams)
    if merged.shape[0] == 0:
        return u_max
    owner, local = torch.cat(owners), torch.cat(locals_)
    nearest = knn(merged, seeds.detach(), 1)[:, 0]                                       # (Ns,)
    out.points[i] = merged[nearest]
    for o, pose in enumerate(poses):
        sel = (owner[nearest] == o).nonzero(as_tuple=True)[0]
        if sel.numel() == 0:
            continue
        p = local[nearest[sel]]
        uniq, inv = torch.unique(p, return_inverse=True)
        mu = _as(batch["grasp_labels_list"][i][o], device, dtype)[uniq]              # (u, V, A, D)
        off = _as(batch["grasp_offsets_list"][i][o], device, dtype)[uniq]
        tol = _as(batch["grasp_tolerance_list"][i][o], device, dtype)[uniq]
        w = off[..., 2]
        u_max = torch.maximum(u_max, mu.max())
        valid = (mu > 0) & (w <= GRASP_MAX_WIDTH)
        point_min = torch.where(valid, mu, torch.full_like(mu, float("inf"))).amin(dim=(2, 3))  # (u, V)
        perm = perms[o]
        out.min_mu[i, sel] = point_min[inv][:, perm]
        obj_view = perm[top_view[sel]]
        out.mu_top[i, sel] = torch.where(valid[inv, obj_view], mu[inv, obj_view], torch.zeros_like(mu[inv, obj_view]))
        out.width_top[i, sel] = w[inv, obj_view]
        out.tol_top[i, sel] = tol[inv, obj_view]
        r_pose = _as(pose, device, dtype)[:, :3]
        out.rot[i, sel] = r_pose @ base_rot[obj_view]
    return u_max
