"""graspnet-baseline's heads: ApproachNet (`view_estimator.vpmodule`), CloudCrop (`grasp_generator.crop`),
OperationNet and ToleranceNet, with the official parameter names and shapes.

The kernel-1 convolutions run as matmuls on channel-major columns (C, R) (`pointnet2.conv_cols` / `bn_cols`): the
same arithmetic and BatchNorm statistics as upstream's Conv1d + BatchNorm1d, several times faster on CPU.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from modfl.models.ops import cylinder_query_multi

from .pointnet2 import SharedMLP, bn_cols, conv_cols


class ApproachNet(nn.Module):
    """Per seed: objectness (2 logits) and a score per template view; conv 256->256->(2+V)->(2+V)."""

    def __init__(self, num_view: int = 300, seed_feature_dim: int = 256):
        super().__init__()
        self.num_view = int(num_view)
        self.conv1 = nn.Conv1d(seed_feature_dim, seed_feature_dim, 1)
        self.conv2 = nn.Conv1d(seed_feature_dim, 2 + self.num_view, 1)
        self.conv3 = nn.Conv1d(2 + self.num_view, 2 + self.num_view, 1)
        self.bn1 = nn.BatchNorm1d(seed_feature_dim)
        self.bn2 = nn.BatchNorm1d(2 + self.num_view)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, c, ns = features.shape
        x = features.transpose(0, 1).reshape(c, b * ns)
        x = torch.relu(bn_cols(self.bn1, conv_cols(self.conv1, x)))
        x = torch.relu(bn_cols(self.bn2, conv_cols(self.conv2, x)))
        x = conv_cols(self.conv3, x).view(-1, b, ns).transpose(0, 1)           # (B, 2+V, Ns)
        return x[:, 0:2].contiguous(), x[:, 2:].transpose(1, 2).contiguous()    # (B, 2, Ns), (B, Ns, V)


class CloudCrop(nn.Module):
    """Cylinder grouping around each seed in its gripper frame, one cylinder per depth (hmax), then a shared MLP.

    The grouped points are centred and rotated into the gripper frame (not radius-normalised); the four depths are
    stacked seed-major (Ns*D groups of K points), so the output is (B, 256, Ns, D) as upstream.
    """

    def __init__(self, nsample: int = 64, cylinder_radius: float = 0.05, hmin: float = -0.02,
                 hmax_list: Sequence[float] = (0.01, 0.02, 0.03, 0.04), widths: Sequence[int] = (3, 64, 128, 256)):
        super().__init__()
        self.nsample, self.radius, self.hmin = int(nsample), float(cylinder_radius), float(hmin)
        self.hmax_list = tuple(float(h) for h in hmax_list)
        self.mlps = SharedMLP(widths)

    def forward(self, seed_xyz: torch.Tensor, pointcloud: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
        b, ns, _ = seed_xyz.shape
        d, k = len(self.hmax_list), self.nsample
        idx = cylinder_query_multi(pointcloud, seed_xyz, rot, self.radius, self.hmin, self.hmax_list, k)
        idx = idx.reshape(b, ns * d * k, 1).expand(-1, -1, 3)                        # seed-major, depth-minor
        grouped = torch.gather(pointcloud, 1, idx).view(b, ns * d, k, 3)
        centre = seed_xyz.repeat_interleave(d, dim=1).unsqueeze(2)                   # (B, Ns*D, 1, 3)
        r = rot.repeat_interleave(d, dim=1)                                          # (B, Ns*D, 3, 3)
        local = torch.matmul(grouped - centre, r)                                    # row vector @ R = R^T (p - c)
        feats = self.mlps(local.permute(3, 0, 1, 2)).max(dim=-1).values             # (256, B, Ns*D)
        return feats.view(-1, b, ns, d).transpose(0, 1)                              # (B, 256, Ns, D)


class _Trunk(nn.Module):
    def __init__(self, out_channels: int, in_dim: int = 256, hidden: int = 128):
        super().__init__()
        self.conv1 = nn.Conv1d(in_dim, hidden, 1)
        self.conv2 = nn.Conv1d(hidden, hidden, 1)
        self.conv3 = nn.Conv1d(hidden, out_channels, 1)
        self.bn1 = nn.BatchNorm1d(hidden)
        self.bn2 = nn.BatchNorm1d(hidden)

    def run(self, vp_features: torch.Tensor) -> torch.Tensor:
        """(B, 256, Ns, D) -> (B, C_out, Ns, D)."""
        b, c, ns, d = vp_features.shape
        x = vp_features.transpose(0, 1).reshape(c, b * ns * d)
        x = torch.relu(bn_cols(self.bn1, conv_cols(self.conv1, x)))
        x = torch.relu(bn_cols(self.bn2, conv_cols(self.conv2, x)))
        return conv_cols(self.conv3, x).view(-1, b, ns, d).transpose(0, 1)


class OperationNet(_Trunk):
    """Per (seed, depth): score, angle-class logits and width for each of the A in-plane angles (3A channels)."""

    def __init__(self, num_angle: int = 12, num_depth: int = 4):
        super().__init__(3 * num_angle)
        self.num_angle, self.num_depth = int(num_angle), int(num_depth)

    def forward(self, vp_features: torch.Tensor) -> dict[str, torch.Tensor]:
        x = self.run(vp_features)
        a = self.num_angle
        return {"grasp_score_pred": x[:, 0:a], "grasp_angle_cls_pred": x[:, a:2 * a],
                "grasp_width_pred": x[:, 2 * a:3 * a]}


class ToleranceNet(_Trunk):
    """Per (seed, depth, angle): the grasp's tolerance to centre displacement (m)."""

    def __init__(self, num_angle: int = 12, num_depth: int = 4):
        super().__init__(num_angle)
        self.num_angle, self.num_depth = int(num_angle), int(num_depth)

    def forward(self, vp_features: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"grasp_tolerance_pred": self.run(vp_features)}
