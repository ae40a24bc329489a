"""The four dense heads of EconomicGrasp (modules `graspable.`, `view.`, `cy_group.`, `grasp_head.`).

Submodule names reproduce the official state-dict keys (e.g. `cy_group.mlps.layer0.bn.bn.weight`,
`grasp_head.global_interaction_module.msa.linears.3.bias`).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from modfl.models.ops import PointwiseConv1d, PointwiseConv2d, cylinder_query


class GraspableNet(nn.Module):
    """Per-point objectness logits (channels 0..1) and graspness (channel 2)."""

    def __init__(self, feat_dim: int):
        super().__init__()
        self.conv_graspable = PointwiseConv1d(feat_dim, 3)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.conv_graspable(features)
        return out[:, :2], out[:, 2]


class ViewNet(nn.Module):
    """Per-seed scores of the template views and a residual feature for the seed."""

    def __init__(self, feat_dim: int, num_view: int):
        super().__init__()
        self.conv1 = PointwiseConv1d(feat_dim, feat_dim)
        self.conv2 = PointwiseConv1d(feat_dim, num_view)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        res = F.relu(self.conv1(features))
        view_score = self.conv2(res).transpose(1, 2).contiguous()  # (B, M, V)
        return view_score, res


def sample_views(view_score: torch.Tensor) -> torch.Tensor:
    """Training-time view choice: one multinomial draw per seed from the min-max normalised (detached) scores.

    A seed whose scores are all equal normalises to all zeros, which `torch.multinomial` rejects; it draws uniformly.
    """
    s = view_score.detach()
    lo = s.min(dim=-1, keepdim=True).values
    hi = s.max(dim=-1, keepdim=True).values
    p = (s - lo) / (hi - lo + 1e-8)
    flat = p.reshape(-1, p.shape[-1])
    dead = flat.sum(dim=-1) <= 0
    flat = torch.where(dead.unsqueeze(-1), torch.ones_like(flat), flat)
    return torch.multinomial(flat, 1).view(s.shape[:-1])


class _BN(nn.Module):
    """BatchNorm2d wrapped as `.bn`, the layout of pointnet2's pytorch_utils (keys `<name>.bn.bn.*`)."""

    def __init__(self, channels: int):
        super().__init__()
        self.bn = nn.BatchNorm2d(channels)

    def forward(self, x):
        return self.bn(x)


class _ConvBNReLU2d(nn.Module):
    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = PointwiseConv2d(cin, cout, bias=False)
        self.bn = _BN(cout)

    def forward(self, x):
        return F.relu(self.bn(self.conv(x)))


class SharedMLP(nn.Sequential):
    """1x1 Conv2d + BN + ReLU layers named `layer0`, `layer1`, ..."""

    def __init__(self, widths: list[int]):
        super().__init__()
        for i in range(len(widths) - 1):
            self.add_module(f"layer{i}", _ConvBNReLU2d(widths[i], widths[i + 1]))


class MultiHeadAttention(nn.Module):
    """Scaled dot-product attention with q, k, v and output projections in `linears.{0,1,2,3}`."""

    def __init__(self, dim: int, heads: int = 1, dropout: float = 0.05):
        super().__init__()
        if dim % heads:
            raise ValueError(f"attention dim {dim} is not divisible by {heads} heads")
        self.dim, self.heads = dim, heads
        self.linears = nn.ModuleList([nn.Linear(dim, dim) for _ in range(4)])
        self.dropout = nn.Dropout(dropout) if dropout > 0 else None

    def forward(self, q, k, v):
        n = q.shape[0]
        hd = self.dim // self.heads
        q, k, v = [lin(t).view(n, -1, self.heads, hd).transpose(1, 2) for lin, t in zip(self.linears[:3], (q, k, v))]
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(hd), dim=-1)
        if self.dropout is not None:
            att = self.dropout(att)  # upstream drops attention probabilities, not outputs
        out = (att @ v).transpose(1, 2).reshape(n, -1, self.dim)
        return self.linears[3](out)


class AttentionModule(nn.Module):
    """Self-attention over a token set with a residual and LayerNorm: LN(x + MHA(x, x, x))."""

    def __init__(self, dim: int, heads: int = 1, dropout: float = 0.05):
        super().__init__()
        self.msa = MultiHeadAttention(dim, heads, dropout)
        self.norm1 = nn.LayerNorm(dim)

    def forward(self, x):
        return self.norm1(x + self.msa(x, x, x))


class CylinderGrouping(nn.Module):
    """CGGI-Net (`cy_group.`): cylinder crop around each seed among the seeds, shared MLP, attention, max-pool."""

    def __init__(self, feat_dim: int, crop_dim: int = 256, nsample: int = 16, radius: float = 0.05,
                 hmin: float = -0.02, hmax: float = 0.04):
        super().__init__()
        self.nsample, self.radius, self.hmin, self.hmax = nsample, radius, hmin, hmax
        self.mlps = SharedMLP([3 + feat_dim, crop_dim, crop_dim])
        self.local_interaction_module = AttentionModule(crop_dim + 3)
        self.mlps2 = SharedMLP([crop_dim + 3, crop_dim, crop_dim])

    def first_layer(self, rel: torch.Tensor, seed_features: torch.Tensor, flat: torch.Tensor) -> torch.Tensor:
        """`mlps.layer0` on the grouped tokens [rel xyz (3), the grouped seed's features (C)], (B, crop, M, ns).

        Every token's C features are a copy of one seed's, so the 1x1 conv's feature part is applied to the M seeds
        and its products gathered, not applied to the M * ns tokens: the same sums split in two (xyz part + feature
        part), 1/ns of the largest GEMM of a `paper` step (issue 25).
        """
        b, _, m, ns = rel.shape
        layer = self.mlps.layer0
        w = layer.conv.weight.view(layer.conv.out_channels, -1)
        per_seed = torch.matmul(w[:, 3:], seed_features)  # (B, crop, M)
        grouped = torch.gather(per_seed, 2, flat.unsqueeze(1).expand(-1, per_seed.shape[1], -1))
        x = grouped.view(b, -1, m, ns) + torch.matmul(w[:, :3], rel.reshape(b, 3, m * ns)).view(b, -1, m, ns)
        return F.relu(layer.bn(x))

    def forward(self, seed_xyz: torch.Tensor, seed_features: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
        """seed_xyz (B, M, 3), seed_features (B, C, M), rot (B, M, 3, 3) -> (B, crop_dim, M)."""
        b, m, _ = seed_xyz.shape
        ns = self.nsample
        idx = cylinder_query(seed_xyz, seed_xyz, rot, self.radius, self.hmin, self.hmax, ns)  # (B, M, ns)
        flat = idx.reshape(b, m * ns)
        grouped_xyz = torch.gather(seed_xyz, 1, flat.unsqueeze(-1).expand(-1, -1, 3)).view(b, m, ns, 3)
        rel = (grouped_xyz - seed_xyz.unsqueeze(2)) / self.radius
        rel = torch.einsum("bmsj,bmjk->bmsk", rel, rot)  # into the grasp frame: R^T (p - c)
        x = self.first_layer(rel.permute(0, 3, 1, 2), seed_features, flat)
        for layer in list(self.mlps.children())[1:]:
            x = layer(x)
        coords = seed_xyz.transpose(1, 2).unsqueeze(-1).expand(-1, -1, -1, ns)
        x = torch.cat([x, coords], dim=1)  # (B, crop+3, M, ns), features first then absolute xyz
        d = x.shape[1]
        tokens = x.permute(0, 2, 3, 1).reshape(b * m, ns, d)
        tokens = self.local_interaction_module(tokens)
        x = tokens.view(b, m, ns, d).permute(0, 3, 1, 2)
        x = self.mlps2(x)
        return x.max(dim=-1).values


class GraspHead(nn.Module):
    """GHLI-Net (`grasp_head.`): angle / depth / width / score branches that attend to each other per seed."""

    def __init__(self, in_dim: int = 256, head_dim: int = 64, num_angle: int = 12, num_depth: int = 4,
                 num_score_bins: int = 6):
        super().__init__()
        self.head_dim = head_dim
        self.conv_angle_feature = PointwiseConv1d(in_dim, head_dim)
        self.conv_depth_feature = PointwiseConv1d(in_dim, head_dim)
        self.conv_width_feature = PointwiseConv1d(in_dim, head_dim)
        self.conv_score_feature = PointwiseConv1d(in_dim, head_dim)
        self.global_interaction_module = AttentionModule(head_dim)
        self.conv_angle = PointwiseConv1d(head_dim, num_angle + 1)  # last class: "no label"
        self.conv_depth = PointwiseConv1d(head_dim, num_depth + 1)
        self.conv_width = PointwiseConv1d(head_dim, 1)
        self.conv_score = PointwiseConv1d(head_dim, num_score_bins)

    def forward(self, features: torch.Tensor) -> dict[str, torch.Tensor]:
        b, _, m = features.shape
        branches = [self.conv_angle_feature, self.conv_depth_feature, self.conv_width_feature, self.conv_score_feature]
        tokens = torch.stack([conv(features).transpose(1, 2) for conv in branches], dim=2)  # (B, M, 4, hd)
        tokens = self.global_interaction_module(tokens.reshape(b * m, 4, self.head_dim)).view(b, m, 4, self.head_dim)
        per = [tokens[:, :, i].transpose(1, 2) for i in range(4)]  # each (B, hd, M)
        return {
            "grasp_angle_pred": self.conv_angle(per[0]),
            "grasp_depth_pred": self.conv_depth(per[1]),
            "grasp_width_pred": self.conv_width(per[2]).squeeze(1),
            "grasp_score_pred": self.conv_score(per[3]),
        }
