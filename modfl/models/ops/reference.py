"""The kernels as they were before issue 25, kept as the baseline that tests compare against and bench/ times.

Not used by the models. `submanifold_conv_reference` is the per-offset gather–matmul–`index_add_` loop with
autograd's gradients (the conv now has a written-out backward); `unique_rows_reference` is the row-wise
`torch.unique` the voxeliser and the stride-2 levels used. FPS is not replaced (see docs/BENCHMARKS.md, issue 25):
`furthest_point_sample_reference` is a copy kept so a faster FPS can be checked pick for pick.
"""

from __future__ import annotations

import torch

from .sparse_tensor import KernelMap

_FPS_ORIGIN_EPS = 1e-3


def submanifold_conv_reference(f: torch.Tensor, kernel: torch.Tensor, km: KernelMap) -> torch.Tensor:
    """(N, Cin) features, (K^3, Cin, Cout) kernel -> (N, Cout), one gather-matmul-scatter per kernel offset."""
    out = f @ kernel[km.center]
    for k, oi, ii in zip(km.offsets_used, km.out_split, km.in_split):
        out.index_add_(0, oi, f.index_select(0, ii) @ kernel[k])
    return out


def furthest_point_sample_reference(xyz: torch.Tensor, npoint: int) -> torch.Tensor:
    """(B, N, 3) -> (B, npoint): start at 0, farthest-first, first index on ties, |p|^2 <= 1e-3 never picked after."""
    b, n, _ = xyz.shape
    out = torch.zeros((b, npoint), dtype=torch.long, device=xyz.device)
    if npoint == 0:
        return out
    pts = xyz.detach().float()
    cols = pts.permute(2, 0, 1).contiguous()
    eligible = (pts * pts).sum(-1) > _FPS_ORIGIN_EPS
    dist = torch.where(eligible, torch.full((b, n), 1e10, device=xyz.device), torch.full((b, n), -1.0, device=xyz.device))
    rows = torch.arange(b, device=xyz.device)
    last = torch.zeros(b, dtype=torch.long, device=xyz.device)
    d = torch.empty((b, n), device=xyz.device)
    tmp = torch.empty((b, n), device=xyz.device)
    for i in range(1, npoint):
        p = pts[rows, last]
        torch.sub(cols[0], p[:, 0:1], out=tmp)
        torch.mul(tmp, tmp, out=d)
        torch.sub(cols[1], p[:, 1:2], out=tmp)
        d.addcmul_(tmp, tmp)
        torch.sub(cols[2], p[:, 2:3], out=tmp)
        d.addcmul_(tmp, tmp)
        torch.minimum(dist, d, out=dist)
        last = torch.argmax(dist, dim=1)
        out[:, i] = last
    return out


def unique_rows_reference(coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The voxel de-duplication as it was: `torch.unique` over rows (row-by-row comparisons on CPU)."""
    return torch.unique(coords, dim=0, return_inverse=True)
