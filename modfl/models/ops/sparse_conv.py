"""Pure-torch sparse 3D convolutions with MinkowskiEngine's weight layout.

Kernels are stored as ME stores them, so official checkpoints load by name and shape:
- K > 1: parameter `kernel` of shape (K^3, C_in, C_out), offset order x fastest (see `sparse_tensor.kernel_offsets`);
- K = 1: a 2-D `kernel` (C_in, C_out), a plain matmul;
- an optional `bias` of shape (1, C_out) (only the backbone's `final` layer has one).

Semantics (all in level-local units):
- submanifold (stride 1, odd K): out[p] = sum_k in[p + off_k] @ W[k] over offsets whose neighbour is occupied;
  output voxels = input voxels.
- stride-2, K = 2: out[q] = sum over children c with floor(c/2) = q of in[c] @ W[c - 2q]; output = the coarser level.
- transposed stride-2, K = 2: out[c] = in[floor(c/2)] @ W[c - 2 floor(c/2)], written onto the finer level the coarse
  level was built from (ME reuses the encoder's coordinates the same way).

Each conv is gathers, one matmul per kernel offset and index_adds, so the same code runs on CPU and CUDA; the
submanifold conv's backward is written out (`_SubmanifoldConv`) rather than left to autograd (issue 25).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .sparse_tensor import SparseTensor


def _me_kaiming_normal_(kernel: torch.Tensor) -> None:
    """ME's kaiming_normal(mode='fan_out', nonlinearity='relu'): the fan counts the kernel volume.

    For a 3-D kernel (K^3, C_in, C_out) fan_out = C_out * K^3; for a 2-D kernel ME's fan rule takes size(0).
    """
    if kernel.ndim == 3:
        fan_out = kernel.shape[2] * kernel.shape[0]
    else:
        fan_out = kernel.shape[0]
    std = math.sqrt(2.0) / math.sqrt(fan_out)
    with torch.no_grad():
        kernel.normal_(0.0, std)


def _me_uniform_(kernel: torch.Tensor, volume: int, out_channels: int) -> None:
    """ME's default reset for kernels that the UNet init leaves alone (the transposed convs)."""
    bound = 1.0 / math.sqrt(out_channels * volume)
    with torch.no_grad():
        kernel.uniform_(-bound, bound)


def _grouped_matmul(rows: torch.Tensor, counts: list[int], kernels: list[torch.Tensor]) -> torch.Tensor:
    """rows are grouped consecutively (counts[i] rows for kernels[i]); returns the concatenated products."""
    if not counts:
        return rows.new_zeros((0, kernels[0].shape[1] if kernels else 0))
    pieces = torch.split(rows, counts, dim=0)
    return torch.cat([p @ w for p, w in zip(pieces, kernels)], dim=0)


class _SubmanifoldConv(torch.autograd.Function):
    """Forward: the per-offset gather-matmul-index_add loop. Backward written out, not left to autograd.

    Autograd's backward of that loop allocates a zero (N, C_in) buffer per offset for index_select's gradient and
    a zero (K^3, C_in, C_out) one per offset for the kernel slice, then sums them: about a quarter of the step. Here
    each offset adds its products straight into one gradient, in the order autograd accumulates them (the offsets in
    reverse, the centre last), and nothing of the forward's gathers is kept for backward.
    """

    @staticmethod
    def forward(ctx, f, kernel, km):
        ctx.km = km
        ctx.save_for_backward(f, kernel)
        out = f @ kernel[km.center]
        for k, oi, ii in zip(km.offsets_used, km.out_split, km.in_split):
            out.index_add_(0, oi, f.index_select(0, ii) @ kernel[k])
        return out

    @staticmethod
    def backward(ctx, grad_out):
        f, kernel = ctx.saved_tensors
        km = ctx.km
        need_f, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_f = torch.zeros_like(f) if need_f else None
        grad_w = torch.zeros_like(kernel) if need_w else None
        for k, oi, ii in reversed(list(zip(km.offsets_used, km.out_split, km.in_split))):
            g = grad_out.index_select(0, oi)
            if need_f:
                grad_f.index_add_(0, ii, g @ kernel[k].t())
            if need_w:
                torch.mm(f.index_select(0, ii).t(), g, out=grad_w[k])
        if need_f:
            grad_f += grad_out @ kernel[km.center].t()
        if need_w:
            torch.mm(f.t(), grad_out, out=grad_w[km.center])
        return grad_f, grad_w, None


class SparseConv3d(nn.Module):
    """Submanifold (stride 1) sparse convolution, kernel size 1, 3 or 5."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, bias: bool = False):
        super().__init__()
        if kernel_size not in (1, 3, 5):
            raise ValueError(f"submanifold kernel size must be 1, 3 or 5, got {kernel_size}")
        self.in_channels, self.out_channels, self.kernel_size = in_channels, out_channels, kernel_size
        shape = (in_channels, out_channels) if kernel_size == 1 else (kernel_size ** 3, in_channels, out_channels)
        self.kernel = nn.Parameter(torch.empty(shape))
        self.bias = nn.Parameter(torch.zeros(1, out_channels)) if bias else None
        _me_kaiming_normal_(self.kernel)

    def forward(self, x: SparseTensor) -> SparseTensor:
        f = x.F
        if self.kernel_size == 1:
            out = f @ self.kernel
        else:
            km = x.level.kernel_map(self.kernel_size)
            out = _SubmanifoldConv.apply(f, self.kernel, km)
        if self.bias is not None:
            out = out + self.bias
        return x.replace(out)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}"


class SparseConvDown(nn.Module):
    """Stride-2 sparse convolution with kernel size 2 (each voxel feeds exactly its parent cell)."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel = nn.Parameter(torch.empty(8, in_channels, out_channels))
        _me_kaiming_normal_(self.kernel)

    def forward(self, x: SparseTensor) -> SparseTensor:
        coarse = x.level.coarser()
        sm = coarse.stride_map_from_finer
        used = [k for k in range(8) if sm.counts[k] > 0]
        rows = x.F.index_select(0, sm.order)
        prods = _grouped_matmul(rows, [sm.counts[k] for k in used], [self.kernel[k] for k in used])
        out = prods.new_zeros((len(coarse), self.out_channels)).index_add(0, sm.parent_sorted, prods)
        return SparseTensor(out, coarse)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size=2, stride=2"


class SparseConvTransposeUp(nn.Module):
    """Transposed stride-2 sparse convolution, kernel size 2, onto the level the input was pooled from."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel = nn.Parameter(torch.empty(8, in_channels, out_channels))
        _me_uniform_(self.kernel, 8, out_channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        fine = x.level.finer
        if fine is None:
            raise ValueError("transposed conv needs a level that was built by a stride-2 conv (it has no finer level)")
        sm = x.level.stride_map_from_finer
        used = [k for k in range(8) if sm.counts[k] > 0]
        rows = x.F.index_select(0, sm.parent_sorted)
        prods = _grouped_matmul(rows, [sm.counts[k] for k in used], [self.kernel[k] for k in used])
        return SparseTensor(prods.index_select(0, sm.inverse_order), fine)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size=2, stride=2, transposed"


class SparseBatchNorm(nn.Module):
    """BatchNorm over the voxel rows; the inner `bn` keeps ME's state-dict names (`<name>.bn.weight`, ...)."""

    def __init__(self, channels: int, eps: float = 1e-5, momentum: float = 0.1):
        super().__init__()
        self.bn = nn.BatchNorm1d(channels, eps=eps, momentum=momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(self.bn(x.F))


def sparse_relu(x: SparseTensor) -> SparseTensor:
    return x.replace(torch.relu(x.F))
