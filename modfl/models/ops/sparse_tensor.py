"""Sparse voxel sets (levels) and features on them, with cached neighbour maps.

A `SparseLevel` is the set of occupied voxels at one tensor stride, stored as level-local integer coordinates
``[b, x, y, z]`` (original voxel coordinate floor-divided by the stride, so neighbours are always one unit apart).
Everything a convolution needs about the geometry -- submanifold kernel maps, the stride-2 parent map, the coarser
level -- is computed once per level and cached on it, because every layer at that stride reuses it (MinkowskiEngine's
coordinate manager plays the same role).

Kernel-offset order follows MinkowskiEngine so that official kernels load unchanged: offset index
``k = ix + K*iy + K*K*iz`` (x fastest); for odd K the offset is ``(i - K//2)``, for K = 2 it is ``i`` (both in units of
the level's stride).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .quantize import unique_rows

# A dense int32 lookup grid is ~10x faster than sorted keys + searchsorted; above this many cells it costs too much
# memory (4 bytes per cell), so the sorted-key path takes over. Tests lower it to exercise both paths.
DENSE_GRID_MAX_CELLS = 1 << 24


def kernel_offsets(kernel_size: int, device=None) -> torch.Tensor:
    """(K^3, 3) integer offsets in MinkowskiEngine order (x fastest), in units of the level stride."""
    k = kernel_size
    r = torch.arange(k, device=device, dtype=torch.long)
    iz, iy, ix = torch.meshgrid(r, r, r, indexing="ij")  # iz slowest, ix fastest after flattening
    offs = torch.stack([ix.reshape(-1), iy.reshape(-1), iz.reshape(-1)], dim=1)
    if k % 2 == 1:
        offs = offs - k // 2
    return offs


@dataclass
class KernelMap:
    """Neighbour pairs for one submanifold kernel: output row `out_idx[j]` reads input row `in_idx[j]`.

    Pairs are grouped by kernel offset in ME order; `counts[k]` pairs belong to offset k. The centre offset of an odd
    kernel is the identity and is left out (the convolution applies it as one dense matmul).
    """

    out_idx: torch.Tensor
    in_idx: torch.Tensor
    counts: list[int]
    offsets_used: list[int]  # kernel indices k, in order, that have at least one pair
    center: int | None

    def __post_init__(self):
        # per-offset views, split once because every conv at this level walks them
        self.out_split = torch.split(self.out_idx, self.counts)
        self.in_split = torch.split(self.in_idx, self.counts)


@dataclass
class StrideMap:
    """How the rows of a fine level map onto their stride-2 parents on the coarse level.

    `parent[i]` is the coarse row of fine row i and `k[i]` its position inside the 2x2x2 cell (ME order). `order` sorts
    the fine rows by k, `counts[k]` rows per k, and `inverse_order` undoes the sort.
    """

    parent: torch.Tensor
    k: torch.Tensor
    order: torch.Tensor
    inverse_order: torch.Tensor
    counts: list[int]
    parent_sorted: torch.Tensor  # parent[order], the parent of each fine row in k-sorted order


class _Lookup:
    """Maps integer coordinates [b, x, y, z] (possibly off the set) to row indices, -1 where absent."""

    def __init__(self, coords: torch.Tensor, pad: int):
        device = coords.device
        self.lo = coords[:, 1:].min(dim=0).values - pad
        hi = coords[:, 1:].max(dim=0).values + pad
        self.size = (hi - self.lo + 1).tolist()
        self.nb = int(coords[:, 0].max().item()) + 1
        sx, sy, sz = self.size
        self.strides = torch.tensor([sx * sy * sz, sy * sz, sz, 1], device=device, dtype=torch.long)
        keys = self._keys(coords)
        n = coords.shape[0]
        cells = self.nb * sx * sy * sz
        if cells <= DENSE_GRID_MAX_CELLS:
            self.grid = torch.full((cells,), -1, dtype=torch.int32, device=device)
            self.grid[keys] = torch.arange(n, dtype=torch.int32, device=device)
            self.sorted_keys = None
        else:
            self.grid = None
            self.sorted_keys, self.sorted_rows = torch.sort(keys)

    def _keys(self, coords: torch.Tensor) -> torch.Tensor:
        rel = torch.cat([coords[..., :1], coords[..., 1:] - self.lo], dim=-1)
        return (rel * self.strides).sum(dim=-1)

    def find(self, coords: torch.Tensor) -> torch.Tensor:
        """Row index of each query coordinate, -1 if not in the set. Queries must lie inside the padded box."""
        return self.find_keys(self._keys(coords))

    def offset_keys(self, offsets: torch.Tensor) -> torch.Tensor:
        """Key deltas of xyz offsets: keys are linear in the coordinates, so neighbour keys are base + delta."""
        return (offsets * self.strides[1:]).sum(dim=-1)

    def find_keys(self, keys: torch.Tensor) -> torch.Tensor:
        if self.grid is not None:
            return self.grid[keys].long()
        pos = torch.searchsorted(self.sorted_keys, keys).clamp_(max=self.sorted_keys.numel() - 1)
        hit = self.sorted_keys[pos] == keys
        return torch.where(hit, self.sorted_rows[pos], torch.full_like(pos, -1))


class SparseLevel:
    """Occupied voxels at one tensor stride; caches kernel maps and the link to the next coarser level."""

    def __init__(self, coords: torch.Tensor, stride: int = 1, finer: "SparseLevel | None" = None):
        if coords.ndim != 2 or coords.shape[1] != 4:
            raise ValueError(f"level coordinates must be (N, 4) [b, x, y, z], got {tuple(coords.shape)}")
        self.coords = coords.long()
        self.stride = stride
        self.finer = finer
        self.stride_map_from_finer: StrideMap | None = None
        self._lookup: _Lookup | None = None
        self._kernel_maps: dict[int, KernelMap] = {}
        self._coarser: SparseLevel | None = None

    def __len__(self) -> int:
        return self.coords.shape[0]

    @property
    def device(self) -> torch.device:
        return self.coords.device

    def _get_lookup(self) -> _Lookup:
        if self._lookup is None:
            self._lookup = _Lookup(self.coords, pad=2)  # pad 2 covers the k5 kernel's reach
        return self._lookup

    def kernel_map(self, kernel_size: int) -> KernelMap:
        """Submanifold neighbour pairs for an odd kernel (built once per level and size)."""
        if kernel_size % 2 != 1 or kernel_size > 5:
            raise ValueError(f"submanifold kernel size must be 1, 3 or 5, got {kernel_size}")
        km = self._kernel_maps.get(kernel_size)
        if km is not None:
            return km
        lookup = self._get_lookup()
        offs = kernel_offsets(kernel_size, self.device)
        center = offs.shape[0] // 2
        n = len(self)
        base = lookup._keys(self.coords)
        nbr = lookup.find_keys(base.unsqueeze(0) + lookup.offset_keys(offs).unsqueeze(1))
        # nbr (K^3, N): the input row that output row p reads at offset k
        nbr[center] = -1
        valid = nbr >= 0
        k_idx, out_idx = valid.nonzero(as_tuple=True)  # row-major: grouped by k, ascending k
        in_idx = nbr[k_idx, out_idx]
        counts_all = valid.sum(dim=1).tolist()
        used = [k for k, c in enumerate(counts_all) if c > 0]
        km = KernelMap(out_idx=out_idx, in_idx=in_idx, counts=[counts_all[k] for k in used], offsets_used=used,
                       center=center if n > 0 else None)
        self._kernel_maps[kernel_size] = km
        return km

    def coarser(self) -> "SparseLevel":
        """The stride-2 parent level (floor(c / 2) per axis), built once; it remembers this level as `finer`."""
        if self._coarser is not None:
            return self._coarser
        c = self.coords
        parent_xyz = torch.div(c[:, 1:], 2, rounding_mode="floor")
        parent_coords = torch.cat([c[:, :1], parent_xyz], dim=1)
        uniq, parent = unique_rows(parent_coords)
        rel = c[:, 1:] - 2 * parent_xyz
        k = rel[:, 0] + 2 * rel[:, 1] + 4 * rel[:, 2]
        order = torch.argsort(k, stable=True)
        inverse_order = torch.empty_like(order)
        inverse_order[order] = torch.arange(order.numel(), device=order.device)
        counts = torch.bincount(k, minlength=8).tolist()
        coarse = SparseLevel(uniq, stride=self.stride * 2, finer=self)
        coarse.stride_map_from_finer = StrideMap(parent=parent, k=k, order=order, inverse_order=inverse_order,
                                                 counts=counts, parent_sorted=parent.index_select(0, order))
        self._coarser = coarse
        return coarse


class SparseTensor:
    """Features (N, C) on a `SparseLevel` (row i of `features` belongs to voxel `level.coords[i]`)."""

    def __init__(self, features: torch.Tensor, level: SparseLevel):
        if features.ndim != 2 or features.shape[0] != len(level):
            raise ValueError(f"features {tuple(features.shape)} do not match a level of {len(level)} voxels")
        self.F = features
        self.level = level

    def replace(self, features: torch.Tensor) -> "SparseTensor":
        return SparseTensor(features, self.level)

    @property
    def C(self) -> torch.Tensor:
        return self.level.coords

    def __repr__(self) -> str:
        return f"SparseTensor(n={len(self.level)}, channels={self.F.shape[1]}, stride={self.level.stride})"


def sparse_cat(*tensors: SparseTensor) -> SparseTensor:
    """Channel concatenation of tensors on the same level (ME.cat); rows are already aligned."""
    level = tensors[0].level
    for t in tensors[1:]:
        if t.level is not level:
            raise ValueError("sparse_cat needs tensors on the same level")
    return SparseTensor(torch.cat([t.F for t in tensors], dim=1), level)
