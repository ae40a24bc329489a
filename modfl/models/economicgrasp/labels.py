"""Economic supervision: turn per-object, object-frame grasp labels into per-seed targets (`process_grasp_labels`).

Label layout per object (what the dataset gives, see `collate.py`): K ranked views per label point; column k of
`rotations`/`depth`/`scores`/`widths` belongs to object-frame view `top_view_index[p, k]`; `view_graspness` has one column
per object-frame view (V = 300).

For each seed (a point in the camera frame) and its sampled scene view v:
1. Object label points are posed into the scene; the seed's label point is its nearest label point over all objects.
2. The template views are rotated by the object's pose; scene view j corresponds to the object view o(j) whose rotated
   direction is nearest to template view j (a many-to-one match: upstream's 1-NN of views).
3. Targets are those of object view o(v) in the point's ranked list; defaults (angle 12 = "no label", depth 4 =
   "no label", score 0, width 0.1) when o(v) is not in the list. The view-graspness target of scene view j is the
   point's view graspness at o(j).
4. valid = (seed to label point < label_distance, 5 mm upstream) and (o(v) was found).
5. The rotation handed to the cylinder grouping is the object view's template rotation (angle 0) turned by the pose,
   so the in-plane angle label stays relative to the frame it was defined in.

Deviation from upstream (documented in docs/economicgrasp.md): upstream maps the ranked list into scene view ids with a
scatter, so when two scene views match the same object view only one of them "finds" its label; here o(v) is looked
up directly, so both do.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from modfl.models.geometry import grasp_views, viewpoint_to_matrix
from modfl.models.ops import knn

VALID_LABEL_DISTANCE = 0.005
NO_LABEL_WIDTH = 0.1


@dataclass
class SeedTargets:
    """Per-seed targets for a batch: all (B, M) except view_graspness (B, M, V) and view_rot (B, M, 3, 3)."""

    angle: torch.Tensor
    depth: torch.Tensor
    score: torch.Tensor
    width: torch.Tensor
    view_graspness: torch.Tensor
    valid: torch.Tensor
    view_rot: torch.Tensor
    valid_points: torch.Tensor  # (B,) seeds within the label distance, for metrics


def _posed_objects(sample: dict, b: int, templates: torch.Tensor, template_rot: torch.Tensor):
    """Per object of scene b: its label points in the camera frame, their object index, the object view of each
    scene view and the scene views' rotations (lists, one entry per object)."""
    device, dtype = templates.device, templates.dtype
    points, obj_of_point, view_match, scene_view_rot = [], [], [], []
    for o, pose in enumerate(sample["object_poses_list"][b]):
        pose = pose.to(device=device, dtype=dtype)
        rot, trans = pose[:, :3], pose[:, 3]
        pts = sample["grasp_points_list"][b][o].to(device=device, dtype=dtype)
        points.append(pts @ rot.T + trans)
        obj_of_point.append(torch.full((pts.shape[0],), o, dtype=torch.long, device=device))
        match = knn(templates @ rot.T, templates).squeeze(1)  # scene view j -> object view o(j)
        view_match.append(match)
        scene_view_rot.append(rot @ template_rot[match])
    return points, obj_of_point, view_match, scene_view_rot


def _scene_targets(seed_xyz: torch.Tensor, view_idx: torch.Tensor, sample: dict, b: int, num_view: int,
                   num_angle: int, num_depth: int, label_distance: float):
    device, dtype = seed_xyz.device, seed_xyz.dtype
    m = seed_xyz.shape[0]
    templates = grasp_views(num_view, device=device, dtype=dtype)
    template_rot = viewpoint_to_matrix(-templates, torch.zeros(num_view, device=device, dtype=dtype))  # (V, 3, 3)

    points, obj_of_point, view_match, scene_view_rot = _posed_objects(sample, b, templates, template_rot)
    defaults = dict(
        angle=torch.full((m,), num_angle, dtype=torch.long, device=device),
        depth=torch.full((m,), num_depth, dtype=torch.long, device=device),
        score=torch.zeros(m, dtype=dtype, device=device),
        width=torch.full((m,), NO_LABEL_WIDTH, dtype=dtype, device=device),
    )
    n_points = sum(p.shape[0] for p in points)
    if n_points == 0:
        # a scene without labelled objects supervises nothing but the dense terms; the grouping uses template frames
        return dict(defaults, view_graspness=torch.zeros((m, num_view), dtype=dtype, device=device),
                    valid=torch.zeros(m, dtype=torch.bool, device=device), view_rot=template_rot[view_idx],
                    valid_points=torch.zeros((), dtype=torch.long, device=device))

    points = torch.cat(points)
    obj_of_point = torch.cat(obj_of_point)
    view_match = torch.stack(view_match)  # (n_obj, V)
    scene_view_rot = torch.stack(scene_view_rot)  # (n_obj, V, 3, 3)

    def cat_field(name, kind):
        return torch.cat([t.to(device=device, dtype=kind) for t in sample[name][b]])

    rotations = cat_field("grasp_rotations_list", torch.long)
    depths = cat_field("grasp_depth_list", torch.long)
    scores = cat_field("grasp_scores_list", dtype)
    widths = cat_field("grasp_widths_list", dtype)
    vgrasp = cat_field("view_graspness_list", dtype)
    topview = cat_field("top_view_index_list", torch.long)

    nn_idx = knn(points, seed_xyz.detach()).squeeze(1)  # (M,)
    dist = (seed_xyz.detach() - points[nn_idx]).norm(dim=-1)
    obj = obj_of_point[nn_idx]
    obj_view = view_match[obj, view_idx]  # (M,) object view of each seed's sampled scene view
    hit = topview[nn_idx] == obj_view.unsqueeze(1)  # (M, K)
    found = hit.any(dim=1)
    k = hit.float().argmax(dim=1)
    rows = nn_idx
    angle = torch.where(found, rotations[rows, k], defaults["angle"])
    depth = torch.where(found, depths[rows, k], defaults["depth"])
    score = torch.where(found, scores[rows, k], defaults["score"])
    width = torch.where(found, widths[rows, k], defaults["width"])
    view_graspness = torch.gather(vgrasp[rows], 1, view_match[obj])  # (M, V) in scene view order
    near = dist < label_distance
    return dict(angle=angle, depth=depth, score=score, width=width, view_graspness=view_graspness,
                valid=near & found, view_rot=scene_view_rot[obj, view_idx], valid_points=near.sum())


def process_grasp_labels(seed_xyz: torch.Tensor, view_idx: torch.Tensor, batch: dict, num_view: int = 300,
                         num_angle: int = 12, num_depth: int = 4,
                         label_distance: float = VALID_LABEL_DISTANCE) -> SeedTargets:
    """Per-seed targets for seeds (B, M, 3) and their sampled view indices (B, M); see the module docstring.

    `label_distance` is upstream's 5 mm; label sets sparser than GraspNet's may need more to supervise any seed.
    """
    per = [_scene_targets(seed_xyz[b], view_idx[b], batch, b, num_view, num_angle, num_depth, label_distance)
           for b in range(seed_xyz.shape[0])]
    stack = {key: torch.stack([p[key] for p in per]) for key in per[0]}
    return SeedTargets(**stack)
