"""PointNet++ backbone of graspnet-baseline (sa1-sa4, fp1-fp2) with the official state-dict names.

Naming follows pointnet2's `pytorch_utils.SharedMLP`: layer i is `layer{i}.conv` (a bias-free 1x1 Conv2d, since BN
follows) and `layer{i}.bn.bn` (the BatchNorm2d sits inside a wrapper named `bn`), then a ReLU without parameters.
So an official checkpoint's `view_estimator.backbone.*` keys load by name.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from modfl.models.ops import ball_query, furthest_point_sample, inverse_distance_weights, three_interpolate, three_nn


def bn_cols(bn: nn.modules.batchnorm._BatchNorm, x: torch.Tensor) -> torch.Tensor:
    """BatchNorm `bn` on channel-major columns (C, R): viewed as one (1, C, R[, 1]) sample, so the statistics (over
    everything but the channel) and the running-stat bookkeeping are the module's own, equal to upstream's over
    (B, C, H, W). On CPU this layout runs the fast contiguous kernels; (R, C) rows are several times slower."""
    shape = (1, x.shape[0], x.shape[1], 1) if isinstance(bn, nn.BatchNorm2d) else (1, x.shape[0], x.shape[1])
    return bn(x.view(shape)).view(x.shape)


def conv_cols(conv: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """A 1x1 Conv1d/Conv2d applied to (C_in, R) columns as one matmul (faster than the convolution on CPU)."""
    w = conv.weight.view(conv.out_channels, conv.in_channels)
    if conv.bias is None:
        return w @ x
    return torch.addmm(conv.bias.unsqueeze(1), w, x)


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

    def cols(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(bn_cols(self.bn.bn, conv_cols(self.conv, x)))


class SharedMLP(nn.Module):
    """1x1 Conv2d + BN + ReLU per consecutive pair of `widths`, as modules `layer0`, `layer1`, ...

    Computed on channel-major tensors: `forward` takes (C, ...) and returns (C_out, ...).
    """

    def __init__(self, widths: Sequence[int]):
        super().__init__()
        for i in range(len(widths) - 1):
            self.add_module(f"layer{i}", _ConvBNReLU(int(widths[i]), int(widths[i + 1])))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        rest = x.shape[1:]
        y = x.reshape(x.shape[0], -1)
        for layer in self.children():
            y = layer.cols(y)
        return y.view(y.shape[0], *rest)


def group_cm(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(B, C, N) values, (B, M, K) indices -> (C, B, M, K), channel-major (the layout the shared MLP runs in)."""
    b, c, _ = values.shape
    _, m, k = idx.shape
    return torch.gather(values.transpose(0, 1), 2, idx.reshape(1, b, m * k).expand(c, b, m * k)).view(c, b, m, k)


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
        grouped = group_cm(xyz.transpose(1, 2), idx) - new_xyz.permute(2, 0, 1).unsqueeze(-1)   # (3, B, M, K)
        grouped = grouped / self.radius                                     # normalize_xyz=True
        if features is not None:
            grouped = torch.cat([grouped, group_cm(features, idx)], dim=0)  # xyz channels first, as upstream
        new_features = self.mlp_module(grouped).max(dim=-1).values         # (C, B, M)
        return new_xyz, new_features.transpose(0, 1).contiguous(), inds


class FPModule(nn.Module):
    """Feature propagation: 3-NN inverse-distance interpolation of the coarse features, concat the skip features."""

    def __init__(self, mlp: Sequence[int]):
        super().__init__()
        self.mlp = SharedMLP(mlp)

    def forward(self, unknown: torch.Tensor, known: torch.Tensor, unknown_feats: torch.Tensor,
                known_feats: torch.Tensor) -> torch.Tensor:
        dist, idx = three_nn(unknown, known)
        interp = three_interpolate(known_feats, idx, inverse_distance_weights(dist))
        x = torch.cat([interp, unknown_feats], dim=1).transpose(0, 1)      # (C, B, n)
        return self.mlp(x).transpose(0, 1).contiguous()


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
