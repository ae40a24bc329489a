"""Voxelisation of batched point clouds (what ME.utils.sparse_collate + sparse_quantize do upstream)."""

from __future__ import annotations

import torch


def voxel_coordinates(points: torch.Tensor, voxel_size: float) -> torch.Tensor:
    """(B, N, 3) metric points -> (B*N, 4) integer [b, x, y, z] with x = floor(px / voxel_size)."""
    b, n, _ = points.shape
    grid = torch.floor(points / voxel_size).long()
    batch = torch.arange(b, device=points.device).repeat_interleave(n).unsqueeze(1)
    return torch.cat([batch, grid.reshape(b * n, 3)], dim=1)


def unique_rows(coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """`torch.unique(coords, dim=0, return_inverse=True)` for (N, D) integer rows, the same outputs, much faster.

    Each row becomes one int64 key, mixed-radix over the per-column ranges with the first column most significant,
    so sorting the keys sorts the rows lexicographically: the unique keys decode to exactly the rows (and the order)
    `unique(dim=0)` returns. `unique(dim=0)` compares rows one by one on CPU and took ~27 % of an inference forward
    (issue 25). Falls back to it when the ranges do not fit 63 bits.
    """
    if coords.shape[0] == 0:
        return torch.unique(coords, dim=0, return_inverse=True)
    c = coords.long()
    lo = c.min(dim=0).values
    span = (c.max(dim=0).values - lo + 1).tolist()
    total = 1
    for s in span:
        total *= s
    if total >= 1 << 62:
        return torch.unique(coords, dim=0, return_inverse=True)
    radix = [1] * len(span)
    for j in range(len(span) - 2, -1, -1):
        radix[j] = radix[j + 1] * span[j + 1]
    keys = ((c - lo) * torch.tensor(radix, device=c.device)).sum(dim=1)
    ukeys, inverse = torch.unique(keys, sorted=True, return_inverse=True)
    rows = torch.empty((ukeys.shape[0], len(span)), dtype=torch.long, device=c.device)
    rest = ukeys
    for j, r in enumerate(radix):
        rows[:, j] = torch.div(rest, r, rounding_mode="floor")
        rest = rest - rows[:, j] * r
    return (rows + lo).to(coords.dtype), inverse


def sparse_quantize(coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unique voxels and the inverse map.

    Returns (unique_coords (V, 4), inverse (N,)) with coords[i] == unique_coords[inverse[i]]. The voxel order (sorted
    lexicographically by [b, x, y, z]) differs from ME's hash order; nothing downstream depends on it, because point
    features are gathered back through `inverse` and BatchNorm statistics do not depend on row order.
    """
    return unique_rows(coords)
