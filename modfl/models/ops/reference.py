"""The kernels as they were before issue 25, kept as the baseline that tests compare against and bench/ times.

Not used by the models. `submanifold_conv_reference` is the per-offset gather–matmul–`index_add_` loop with
autograd's gradients (the conv now has a written-out backward); `unique_rows_reference` is the row-wise
`torch.unique` the voxeliser and the stride-2 levels used. FPS and kNN are not replaced (docs/BENCHMARKS.md, issue 25).
"""

from __future__ import annotations

import torch

from .sparse_tensor import KernelMap


def submanifold_conv_reference(f: torch.Tensor, kernel: torch.Tensor, km: KernelMap) -> torch.Tensor:
    """(N, Cin) features, (K^3, Cin, Cout) kernel -> (N, Cout), one gather-matmul-scatter per kernel offset."""
    out = f @ kernel[km.center]
    for k, oi, ii in zip(km.offsets_used, km.out_split, km.in_split):
        out.index_add_(0, oi, f.index_select(0, ii) @ kernel[k])
    return out


def unique_rows_reference(coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The voxel de-duplication as it was: `torch.unique` over rows (row-by-row comparisons on CPU)."""
    return torch.unique(coords, dim=0, return_inverse=True)
