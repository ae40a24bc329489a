"""Voxelisation of batched point clouds (what ME.utils.sparse_collate + sparse_quantize do upstream)."""

from __future__ import annotations

import torch


def voxel_coordinates(points: torch.Tensor, voxel_size: float) -> torch.Tensor:
    """(B, N, 3) metric points -> (B*N, 4) integer [b, x, y, z] with x = floor(px / voxel_size)."""
    b, n, _ = points.shape
    grid = torch.floor(points / voxel_size).long()
    batch = torch.arange(b, device=points.device).repeat_interleave(n).unsqueeze(1)
    return torch.cat([batch, grid.reshape(b * n, 3)], dim=1)


def sparse_quantize(coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unique voxels and the inverse map.

    Returns (unique_coords (V, 4), inverse (N,)) with coords[i] == unique_coords[inverse[i]]. The voxel order (sorted
    lexicographically by [b, x, y, z]) differs from ME's hash order; nothing downstream depends on it, because point
    features are gathered back through `inverse` and BatchNorm statistics do not depend on row order.
    """
    uniq, inverse = torch.unique(coords, dim=0, return_inverse=True)
    return uniq, inverse
