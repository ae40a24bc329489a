"""PointNet++ backbone of graspnet-baseline (sa1-sa4, fp1-fp2) with the official state-dict names.

Naming follows pointnet2's `pytorch_utils.SharedMLP`: layer i is `layer{i}.conv` (a bias-free 1x1 Conv2d, since BN
follows) and `layer{i}.bn.bn` (the BatchNorm2d sits inside a wrapper named `bn`), then a ReLU without parameters.
So an official checkpoint's `view_estimator.backbone.*` keys load by name.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from modfl.models.ops import (ball_query, furthest_point_sample, group_points, inverse_distance_weights,
                              three_interpolate, three_nn)


class _BNWrap(nn.Module):
    """Holds the BatchNorm2d as `.bn` so its keys read `layer{i}.bn.bn.*` as upstream's."""

    def __init__(self, channels: int):
        super().__init__()
        self.bn = nn.BatchNorm2d(channels)
        nn.init.ones_(self.bn.weight)
        nn.init.zeros_(self.bn.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.bn(x)


class _ConvBNReLU(nn.Module):
    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, kernel_size=1, bias=False)
        nn.init.kaiming_normal_(self.conv.weight)  # pointnet2's default init for these convs
        self.bn = _BNWrap(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.bn(self.conv(x)))


class SharedMLP(nn.Module):
    """1x1 Conv2d + BN + ReLU per consecutive pair of `widths`, as modules `layer0`, `layer1`, ..."""

    def __init__(self, widths: Sequence[int]):
        super().__init__()
        for i in range(len(widths) - 1):
            self.add_module(f"layer{i}", _ConvBNReLU(int(widths[i]), int(widths[i + 1])))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.children():
            x = layer(x)
        return x


class SAModule(nn.Module):
    """Set abstraction: FPS -> ball query -> group (local xyz / radius, then features) -> shared MLP -> max-pool.

    `mlp[0]` is the input feature width; 3 is added for the grouped xyz (upstream's `use_xyz=True`), which come
    first in the channel order, so official conv weights line up.
    """

    def __init__(self, npoint: int, radius: float, nsample: int, mlp: Sequence[int]):
        super().__init__()
        self.npoint, self.radius, self.nsample = int(npoint), float(radius), int(nsample)
        widths = [int(mlp[0]) + 3] + [int(c) for c in mlp[1:]]
        self.mlp_module = SharedMLP(widths)

    def forward(self, xyz: torch.Tensor, features: torch.Tensor | None):
        inds = furthest_point_sample(xyz, self.npoint)                      # (B, M)
        new_xyz = torch.gather(xyz, 1, inds.unsqueeze(-1).expand(-1, -1, 3))
        idx = ball_query(xyz, new_xyz, self.radius, self.nsample)           # (B, M, K)
        grouped = group_points(xyz.transpose(1, 2), idx) - new_xyz.transpose(1, 2).unsqueeze(-1)
        grouped = grouped / self.radius                                     # normalize_xyz=True
        if features is not None:
            grouped = torch.cat([grouped, group_points(features, idx)], dim=1)
        new_features = self.mlp_module(grouped).max(dim=-1).values         # (B, C, M)
        return new_xyz, new_features, inds


class FPModule(nn.Module):
    """Feature propagation: 3-NN inverse-distance interpolation of the coarse features, concat the skip features."""

    def __init__(self, mlp: Sequence[int]):
        super().__init__()
        self.mlp = SharedMLP(mlp)

    def forward(self, unknown: torch.Tensor, known: torch.Tensor, unknown_feats: torch.Tensor,
                known_feats: torch.Tensor) -> torch.Tensor:
        dist, idx = three_nn(unknown, known)
        interp = three_interpolate(known_feats, idx, inverse_distance_weights(dist))
        x = torch.cat([interp, unknown_feats], dim=1).unsqueeze(-1)
        return self.mlp(x).squeeze(-1)


class Pointnet2Backbone(nn.Module):
    """sa1..sa4 then fp1 (sa4 -> sa3) and fp2 (sa3 -> sa2). Outputs live on the sa2 points (the seeds)."""

    def __init__(self, npoints: Sequence[int] = (2048, 1024, 512, 256), radii=(0.04, 0.1, 0.2, 0.3),
                 nsamples=(64, 32, 16, 16)):
        super().__init__()
        if not all(npoints[i] >= npoints[i + 1] for i in range(3)):
            raise ValueError(f"SA npoints must not increase, got {tuple(npoints)}")
        self.sa1 = SAModule(npoints[0], radii[0], nsamples[0], [0, 64, 64, 128])
        self.sa2 = SAModule(npoints[1], radii[1], nsamples[1], [128, 128, 128, 256])
        self.sa3 = SAModule(npoints[2], radii[2], nsamples[2], [256, 128, 128, 256])
        self.sa4 = SAModule(npoints[3], radii[3], nsamples[3], [256, 128, 128, 256])
        self.fp1 = FPModule([256 + 256, 256, 256])
        self.fp2 = FPModule([256 + 256, 256, 256])

    def forward(self, xyz: torch.Tensor) -> dict[str, torch.Tensor]:
        sa1_xyz, sa1_f, sa1_inds = self.sa1(xyz, None)
        sa2_xyz, sa2_f, _ = self.sa2(sa1_xyz, sa1_f)
        sa3_xyz, sa3_f, _ = self.sa3(sa2_xyz, sa2_f)
        sa4_xyz, sa4_f, _ = self.sa4(sa3_xyz, sa3_f)
        f = self.fp1(sa3_xyz, sa4_xyz, sa3_f, sa4_f)
        f = self.fp2(sa2_xyz, sa3_xyz, sa2_f, f)
        # sa2 samples the FPS-ordered sa1 points, so its picks are 0..M-1 (FPS prefix property) and the seeds' indices
        # into the input cloud are sa1's first M picks
        return {"fp2_features": f, "fp2_xyz": sa2_xyz, "fp2_inds": sa1_inds[:, : sa2_xyz.shape[1]]}
