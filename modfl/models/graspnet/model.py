"""graspnet-baseline (Fang et al., CVPR 2020) in pure torch, as a modfl model with five modules.

Data flow (B scenes, N points, Ns seeds): PointNet++ (sa1-sa4, fp1-fp2) -> seed features on the sa2 points ->
ApproachNet (objectness, 300 view scores, argmax view) -> [training: labels matched to the seeds and the top view]
-> CloudCrop (4 cylinders per seed in the gripper frame) -> OperationNet (score / angle / width per angle and depth)
and ToleranceNet -> (training) losses / (inference) 17-float grasps.

State-dict names are upstream's (`view_estimator.backbone.*`, `view_estimator.vpmodule.*`, `grasp_generator.crop.*`,
`grasp_generator.operation.*`, `grasp_generator.tolerance.*`), so an official `model_state_dict` loads by name.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from modfl.core.partition import ModulePartition
from modfl.errors import UserError
from modfl.models.checkpoints import load_official_state_dict
from modfl.models.evalmode import eval_mode
from modfl.models.geometry import grasp_views, viewpoint_to_matrix

from .collate import check_labels, check_points
from .decode import decode_grasps
from .labels import process_grasp_labels
from .loss import THRESH_BAD, graspnet_losses
from .modules import ApproachNet, CloudCrop, OperationNet, ToleranceNet
from .pointnet2 import Pointnet2Backbone

MODULE_PREFIXES = [("backbone", "view_estimator.backbone."), ("approach", "view_estimator.vpmodule."),
                   ("crop", "grasp_generator.crop."), ("operation", "grasp_generator.operation."),
                   ("tolerance", "grasp_generator.tolerance.")]


class _Stage1(nn.Module):
    def __init__(self, sa_npoints, sa_radii, sa_nsamples, num_view):
        super().__init__()
        self.backbone = Pointnet2Backbone(sa_npoints, sa_radii, sa_nsamples)
        self.vpmodule = ApproachNet(num_view, 256)


class _Stage2(nn.Module):
    def __init__(self, num_angle, num_depth, crop_nsample, cylinder_radius, hmin, hmax_list):
        super().__init__()
        self.crop = CloudCrop(crop_nsample, cylinder_radius, hmin, hmax_list)
        self.operation = OperationNet(num_angle, num_depth)
        self.tolerance = ToleranceNet(num_angle, num_depth)


class GraspNet(nn.Module):
    task = "gpd"

    def __init__(self, num_points: int = 20000, sa_npoints: Sequence[int] = (2048, 1024, 512, 256),
                 sa_radii: Sequence[float] = (0.04, 0.1, 0.2, 0.3), sa_nsamples: Sequence[int] = (64, 32, 16, 16),
                 num_view: int = 300, num_angle: int = 12, num_depth: int = 4, crop_nsample: int = 64,
                 cylinder_radius: float = 0.05, hmin: float = -0.02,
                 hmax_list: Sequence[float] = (0.01, 0.02, 0.03, 0.04), bn_momentum: float = 0.1):
        super().__init__()
        if len(hmax_list) != num_depth:
            raise UserError(f"hmax_list has {len(hmax_list)} entries but num_depth is {num_depth}; give one per depth")
        if len(sa_npoints) != 4 or sa_npoints[0] > num_points:
            raise UserError(f"sa_npoints {tuple(sa_npoints)} must be 4 counts with the first <= num_points ({num_points})")
        self.config = dict(num_points=num_points, sa_npoints=tuple(sa_npoints), sa_radii=tuple(sa_radii),
                           sa_nsamples=tuple(sa_nsamples), num_view=num_view, num_angle=num_angle,
                           num_depth=num_depth, crop_nsample=crop_nsample, cylinder_radius=cylinder_radius,
                           hmin=hmin, hmax_list=tuple(hmax_list), bn_momentum=bn_momentum)
        self.num_points, self.num_view = int(num_points), int(num_view)
        self.num_angle, self.num_depth = int(num_angle), int(num_depth)
        self.num_seeds = int(sa_npoints[1])
        self.view_estimator = _Stage1(sa_npoints, sa_radii, sa_nsamples, num_view)
        self.grasp_generator = _Stage2(num_angle, num_depth, crop_nsample, cylinder_radius, hmin, hmax_list)
        self.register_buffer("template_views", grasp_views(num_view), persistent=False)
        # upstream's train.py starts every BN at momentum 0.5 and halves it every 2 epochs (floor 0.001); modfl's
        # trainer has no BN schedule, so the momentum is a constant knob (torch's 0.1 by default)
        for mod in self.modules():
            if isinstance(mod, nn.modules.batchnorm._BatchNorm):
                mod.momentum = float(bn_momentum)

    # -- modfl model contract ---------------------------------------------------------------------------------------
    def partition(self) -> ModulePartition:
        return ModulePartition.from_prefixes(MODULE_PREFIXES)

    def training_loss(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """Weighted graspnet-baseline loss of one batch, its terms (unweighted) and a few diagnostics."""
        out = self.forward(batch, with_labels=True)
        loss, terms = graspnet_losses(out, out["objectness_label"], out["targets"])
        mask, target_angle = terms.pop("_grasp_mask"), terms.pop("_target_angle")
        metrics = {f"loss_{k}": float(v.detach()) for k, v in terms.items()}
        metrics["loss"] = float(loss.detach())
        obj = out["objectness_label"]
        metrics["objectness_acc"] = float((out["objectness_score"].argmax(1) == obj).float().mean())
        metrics["object_seed_frac"] = float(obj.float().mean())
        metrics["grasp_target_frac"] = float(mask.float().mean())
        if bool(mask.any()):
            metrics["angle_acc"] = float((out["grasp_angle_cls_pred"].argmax(1) == target_angle)[mask].float().mean())
        return loss, metrics

    @torch.no_grad()
    def predict(self, batch: Mapping[str, Any]) -> list[np.ndarray]:
        """(M, 17) GraspNet grasp rows per scene (seeds predicted as object), camera frame; eval mode, restored."""
        with eval_mode(self):
            out = self.forward(batch, with_labels=False)
        return decode_grasps(out, self.num_angle)

    # -- network ----------------------------------------------------------------------------------------------------
    def forward(self, batch: Mapping[str, Any], with_labels: bool | None = None) -> dict[str, Any]:
        """Network outputs under upstream's `end_points` names. `with_labels` defaults to `self.training`."""
        if with_labels is None:
            with_labels = self.training
        conv = self.view_estimator.vpmodule.conv1.weight
        device, dtype = conv.device, conv.dtype
        xyz = check_points(batch).to(device=device, dtype=dtype)
        b, n, _ = xyz.shape
        out: dict[str, Any] = {"point_clouds": xyz}
        out.update(self.view_estimator.backbone(xyz))
        objectness, view_score = self.view_estimator.vpmodule(out["fp2_features"])
        out["objectness_score"], out["view_score"] = objectness, view_score
        top_score, top_inds = view_score.detach().max(dim=2)
        vp = self.template_views.to(dtype)[top_inds]
        out["grasp_top_view_inds"], out["grasp_top_view_score"], out["grasp_top_view_xyz"] = top_inds, top_score, vp
        if with_labels:
            check_labels(batch, n, (self.num_view, self.num_angle, self.num_depth))
            obj = torch.as_tensor(batch["objectness_label"]).to(device).reshape(b, n).long()
            out["objectness_label"] = (torch.gather(obj, 1, out["fp2_inds"]) > 0).long()
            targets = process_grasp_labels(out["fp2_xyz"], top_inds, batch, self.template_views, self.num_angle,
                                           self.num_depth)
            out["targets"] = targets
            seeds, rot = targets.grasp_point, targets.view_rot
        else:
            seeds = out["fp2_xyz"]
            rot = viewpoint_to_matrix(-vp, torch.zeros(vp.shape[:-1], device=device, dtype=dtype))
        out["grasp_top_view_rot"] = rot
        vp_features = self.grasp_generator.crop(seeds, xyz, rot)
        out.update(self.grasp_generator.operation(vp_features))
        out.update(self.grasp_generator.tolerance(vp_features))
        return out

    # -- checkpoints ------------------------------------------------------------------------------------------------
    def load_official_state_dict(self, state_dict: Mapping[str, torch.Tensor], strict: bool = True) -> None:
        """Load an official graspnet-baseline `model_state_dict` (a leading `module.` is stripped).

        Missing, unexpected or mis-shaped keys raise a UserError naming the first few.
        """
        load_official_state_dict(self, state_dict, strict, shapes_of="graspnet-baseline", keys_of="graspnet-baseline")


__all__ = ["GraspNet", "MODULE_PREFIXES", "THRESH_BAD"]
