"""The EconomicGrasp network (Wu et al., ECCV 2024) in pure torch, as a modfl model with five modules.

Data flow (B scenes, N points, M seeds): voxelise -> TDUnet -> per-point features -> GraspableNet (objectness,
graspness) -> FPS over the predicted graspable points -> ViewNet (view scores, residual) -> labels / view choice ->
CGGI cylinder grouping among the seeds -> GHLI heads -> (training) losses / (inference) 17-float grasps.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import torch
from torch import nn

from modfl.core.partition import ModulePartition
from modfl.errors import UserError
from modfl.models.checkpoints import load_official_state_dict
from modfl.models.evalmode import eval_mode
from modfl.models.geometry import grasp_views, viewpoint_to_matrix
from modfl.models.ops import SparseLevel, SparseTensor, furthest_point_sample, sparse_quantize, voxel_coordinates

from .backbone import TDUnet
from .collate import check_labels, check_points
from .decode import decode_grasps
from .heads import CylinderGrouping, GraspableNet, GraspHead, ViewNet, sample_views
from .labels import process_grasp_labels
from .loss import LOSS_WEIGHTS, economic_losses, score_class

MODULE_PREFIXES = [("backbone", "backbone."), ("graspable", "graspable."), ("view", "view."),
                   ("cy_group", "cy_group."), ("grasp_head", "grasp_head.")]


class EconomicGrasp(nn.Module):
    """EconomicGrasp with the official state-dict layout (`backbone.`, `graspable.`, `view.`, `cy_group.`, `grasp_head.`)."""

    task = "gpd"

    def __init__(self, planes=(32, 64, 128, 256, 192, 192, 192, 192), init_dim: int = 32, seed_feat_dim: int = 512,
                 num_points: int = 20000, num_seeds: int = 1024, num_view: int = 300, num_angle: int = 12,
                 num_depth: int = 4, nsample: int = 16, cylinder_radius: float = 0.05, hmin: float = -0.02,
                 hmax: float = 0.04, graspness_threshold: float = 0.1, label_distance: float = 0.005,
                 crop_dim: int = 256, head_dim: int = 64, voxel_size: float = 0.005, score_decode: str = "softmax"):
        super().__init__()
        if score_decode not in ("softmax", "raw"):
            raise UserError(f"score_decode must be 'softmax' or 'raw', got {score_decode!r}")
        self.config = dict(planes=tuple(planes), init_dim=init_dim, seed_feat_dim=seed_feat_dim, num_points=num_points,
                           num_seeds=num_seeds, num_view=num_view, num_angle=num_angle, num_depth=num_depth,
                           nsample=nsample, cylinder_radius=cylinder_radius, hmin=hmin, hmax=hmax,
                           graspness_threshold=graspness_threshold, label_distance=label_distance,
                           crop_dim=crop_dim, head_dim=head_dim,
                           voxel_size=voxel_size, score_decode=score_decode)
        self.num_points, self.num_seeds, self.num_view = num_points, num_seeds, num_view
        self.num_angle, self.num_depth = num_angle, num_depth
        self.voxel_size, self.graspness_threshold, self.score_decode = voxel_size, graspness_threshold, score_decode
        self.label_distance = label_distance
        self.backbone = TDUnet(3, seed_feat_dim, planes, init_dim)
        self.graspable = GraspableNet(seed_feat_dim)
        self.view = ViewNet(seed_feat_dim, num_view)
        self.cy_group = CylinderGrouping(seed_feat_dim, crop_dim, nsample, cylinder_radius, hmin, hmax)
        self.grasp_head = GraspHead(crop_dim, head_dim, num_angle, num_depth)
        self.register_buffer("template_views", grasp_views(num_view), persistent=False)

    # -- modfl model contract ---------------------------------------------------------------------------------------
    def partition(self) -> ModulePartition:
        return ModulePartition.from_prefixes(MODULE_PREFIXES)

    def training_loss(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """Weighted EconomicGrasp loss of one batch and its terms (unweighted) plus a few diagnostics."""
        out = self.forward(batch, with_labels=True)
        loss, terms = economic_losses(out, out["objectness_label"], out["graspness_label"], out["targets"])
        metrics = {f"loss_{k}": float(v.detach()) for k, v in terms.items()}
        metrics["loss"] = float(loss.detach())
        t = out["targets"]
        valid = t.valid
        metrics["valid_seed_frac"] = float(valid.float().mean())
        metrics["graspable_points"] = float(out["graspable_count"].float().mean())
        metrics["objectness_acc"] = float((out["objectness_score"].argmax(1) == out["objectness_label"]).float().mean())
        if bool(valid.any()):
            metrics["angle_acc"] = float((out["grasp_angle_pred"].argmax(1) == t.angle)[valid].float().mean())
            metrics["score_acc"] = float((out["grasp_score_pred"].argmax(1) == score_class(t.score))[valid].float().mean())
        return loss, metrics

    @torch.no_grad()
    def predict(self, batch: Mapping[str, Any]) -> list[np.ndarray]:
        """(M, 17) GraspNet grasp rows per scene, camera frame; runs in eval mode and restores the previous mode."""
        with eval_mode(self):
            out = self.forward(batch, with_labels=False)
        return decode_grasps(out, self.num_angle, self.score_decode)

    # -- network ----------------------------------------------------------------------------------------------------
    def _device(self) -> torch.device:
        return self.graspable.conv_graspable.weight.device

    def forward(self, batch: Mapping[str, Any], with_labels: bool | None = None) -> dict[str, Any]:
        """Network outputs (upstream `end_points` names). `with_labels` defaults to `self.training`.

        With labels the cylinder grouping uses the ground-truth frame of a *sampled* view and the outputs include
        `targets`; without, it uses the argmax view (upstream's test path).
        """
        if with_labels is None:
            with_labels = self.training
        device = self._device()
        dtype = self.graspable.conv_graspable.weight.dtype
        xyz = check_points(batch).to(device=device, dtype=dtype)
        b, n, _ = xyz.shape
        out: dict[str, Any] = {"point_clouds": xyz}
        if with_labels:
            check_labels(batch, n, self.num_view)
            obj = torch.as_tensor(batch["objectness_label"]).to(device).reshape(b, n).long()
            out["objectness_label"] = (obj > 0).long()
            out["graspness_label"] = torch.as_tensor(batch["graspness_label"]).to(device=device, dtype=dtype).reshape(b, n)

        # 1. voxelise; the input features are constant ones (colour is not used)
        coords, inverse = sparse_quantize(voxel_coordinates(xyz, self.voxel_size))
        level = SparseLevel(coords)
        feats = self.backbone(SparseTensor(torch.ones((len(level), 3), device=device, dtype=dtype), level)).F

        # 2. objectness / graspness and the predicted graspable mask (used for training too, as upstream)
        objectness, graspness = self._point_scores(feats, inverse, b, n)
        out["objectness_score"], out["graspness_score"] = objectness, graspness
        mask = (objectness.argmax(dim=1) == 1) & (graspness > self.graspness_threshold)
        out["graspable_count"] = mask.sum(dim=1)
        # documented fallback: a scene with no predicted graspable point seeds from all its points
        mask = mask | (out["graspable_count"] == 0).unsqueeze(1)

        # 3. FPS over the graspable points of each scene, in original point order (= upstream's masked subset order)
        idx = self._sample_seeds(xyz, mask)
        seed_xyz = torch.gather(xyz, 1, idx.unsqueeze(-1).expand(-1, -1, 3))
        seed_feats = self._seed_features(feats, inverse, idx)
        out["xyz_graspable"] = seed_xyz

        # 4. views
        view_score, res = self.view(seed_feats)
        out["view_score"] = view_score
        seed_feats = seed_feats + res
        if with_labels:
            view_idx = sample_views(view_score)
            targets = process_grasp_labels(seed_xyz, view_idx, batch, self.num_view, self.num_angle, self.num_depth,
                                           self.label_distance)
            out["targets"] = targets
            rot = targets.view_rot
        else:
            view_idx = view_score.argmax(dim=-1)
            vp = self.template_views.to(dtype)[view_idx]
            out["grasp_top_view_xyz"] = vp
            rot = viewpoint_to_matrix(-vp, torch.zeros(vp.shape[:-1], device=device, dtype=dtype))
        out["grasp_top_view_inds"] = view_idx

        # 5. cylinder grouping among the seeds, then the interacting heads
        group = self.cy_group(seed_xyz, seed_feats, rot)
        out.update(self.grasp_head(group))
        return out

    # A point's features are its voxel's, so the 1x1 graspable head runs on the voxels and its scores, like the
    # seeds' features, are gathered to the points: the same values as upstream's per-point head without the (B, C, N)
    # point-feature copy, whose backward (a scatter of N x C rows) was a fifth of a `paper` train step (issue 25).
    def _point_scores(self, feats: torch.Tensor, inverse: torch.Tensor, b: int, n: int):
        """Voxel features (V, C) -> objectness (B, 2, N) and graspness (B, N) per point."""
        vox_obj, vox_grasp = self.graspable(feats.t().unsqueeze(0))  # (1, 2, V), (1, V)
        objectness = vox_obj[0].index_select(1, inverse).view(2, b, n).transpose(0, 1)
        return objectness, vox_grasp[0].index_select(0, inverse).view(b, n)

    def _seed_features(self, feats: torch.Tensor, inverse: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """Voxel features (V, C) and seed point indices (B, M) -> seed features (B, C, M)."""
        b, m = idx.shape
        seed_vox = inverse.view(b, -1).gather(1, idx)  # each seed's voxel row
        return feats.index_select(0, seed_vox.reshape(-1)).view(b, m, -1).transpose(1, 2)

    def _sample_seeds(self, xyz: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """FPS indices (B, M) into the full cloud, restricted to `mask` and starting at its first point."""
        b, n, _ = xyz.shape
        order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)  # masked points first, original order kept
        count = mask.sum(dim=1)
        width = int(count.max())
        sub_idx = order[:, :width]
        sub = torch.gather(xyz, 1, sub_idx.unsqueeze(-1).expand(-1, -1, 3))
        # pad rows of scenes with fewer graspable points by repeating their first point (never picked before it is)
        pos = torch.arange(width, device=xyz.device).unsqueeze(0)
        pad = pos >= count.unsqueeze(1)
        sub = torch.where(pad.unsqueeze(-1), sub[:, :1].expand_as(sub), sub)
        picks = furthest_point_sample(sub, self.num_seeds)
        return torch.gather(sub_idx, 1, picks)

    # -- checkpoints ------------------------------------------------------------------------------------------------
    def load_official_state_dict(self, state_dict: Mapping[str, torch.Tensor], strict: bool = True) -> None:
        """Load an official EconomicGrasp state dict (same names and shapes), e.g. `checkpoint['model_state_dict']`.

        A leading `module.` (DataParallel) is stripped. Missing, unexpected or mis-shaped keys raise a UserError that
        names the first few, so a checkpoint of another preset fails clearly.
        """
        load_official_state_dict(self, state_dict, strict, shapes_of="this preset", keys_of="EconomicGrasp",
                                 shape_hint="; build the model with the preset it was trained with")


__all__ = ["EconomicGrasp", "MODULE_PREFIXES", "LOSS_WEIGHTS"]
