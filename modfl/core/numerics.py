"""Squared norms and dot products of float32 tensors to float64 accuracy, at close to float32 cost.

Why not the obvious calls: a float32 norm or BLAS dot over a million-element tensor accumulates in float32 lanes, so its
relative error grows with the length (1e-4 on 3 M elements, measured); that is what put S_m off by 2e-5 and made
FedLAMA's spread sum_c p_c ||dw_c||^2 - ||G||^2 cancel to a 26 % error at a relative spread of 1e-4. Casting to float64
first (`vector_norm(t, dtype=torch.float64)`) materialises a double copy and is ~90x slower. Here the tensor is viewed
as rows of ROW elements: each row is reduced in float32 (short sums, so each is accurate to ~1e-7 and the row errors
are independent), and the row results are summed in float64; elements that do not fill a row are summed in float64
directly. The per-element reads are the same single pass a float32 norm makes.

The row reductions are one batched matrix product, `bmm` of (rows, 1, ROW) by (rows, ROW, 1): a BLAS dot per row, no
temporary, and as fast as a single float32 `torch.dot` over the whole tensor (a row-wise `vector_norm` was 9 % slower,
a chunked multiply-and-sum 1.4x; docs/BENCHMARKS.md, issue 11). The second operand must be the transpose of a
(rows, 1, ROW) view, not a (rows, ROW, 1) view: the two have the same elements, but the latter's strides send BLAS
down a path 5x slower (measured).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch._utils import _flatten_dense_tensors

#: row length of the blocked reductions (float32 partial sums over ROW elements, then float64 across rows)
ROW = 2048
#: tensors with fewer rows than this are reduced in float64 outright (a few rows would not average the rounding out)
ROWS_MIN = 16


def reduced_whole(numel: int) -> bool:
    """Whether `SqNorms` reduces a tensor of `numel` elements in float64 outright (too few rows to average out)."""
    return numel < ROWS_MIN * ROW


class SqNorms:
    """||t||^2 for each tensor of a fixed list of shapes, as Python floats accurate to ~5e-8 relative (a float32 norm
    is off by 1e-4 on 3 M elements).

    Tensors of at least ROWS_MIN rows take the blocked path (one kernel call each; the row errors are independent and
    average out over the rows). Smaller tensors and the leftover elements of the rows are gathered into one float64
    vector and summed there per tensor (they are small, so the float64 work is cheap, and four kernel calls serve all
    of them; a float32 norm would keep its own ~2e-7 rounding there). The plan is made once per shape list, so a call
    costs a few Python operations per tensor. A plan owns a work buffer: one plan per caller, not shared across threads.
    A NaN/Inf anywhere gives a non-finite result; so do float32 values whose squares overflow (a row's float32 sum of
    squares is inf then).

    The gather is one C++ call (`_flatten_dense_tensors`: view and concatenate) and the per-tensor sums one numpy
    `reduceat`, because on a state dict of ~200 small tensors one torch call per tensor (a reshape, a norm) costs more
    than reading their elements: ~1-3 us each, measured on the `paper` preset (docs/BENCHMARKS.md). `with_small` hands
    the gathered small tensors back, so the accumulator can fold them with one call per update as well.
    """

    def __init__(self, numels: Sequence[int]):
        self.n = len(numels)
        self.big: list[tuple[int, int]] = []       # (index, elements in full rows)
        self.small: list[int] = []                 # whole tensors reduced in float64
        self.tails: list[tuple[int, int]] = []     # (index, first element of the leftover) of big tensors
        for i, n in enumerate(numels):
            m = 0 if reduced_whole(n) else n - n % ROW
            if m:
                self.big.append((i, m))
                if m < n:
                    self.tails.append((i, m))
            else:
                self.small.append(i)
        self._rest_owner = self.small + [i for i, _ in self.tails]
        rows = [m // ROW for _, m in self.big]
        rest = [numels[i] for i in self.small] + [numels[i] - m for i, m in self.tails]
        #: elements of the gathered small tensors (the head of the gather; the big tensors' leftovers follow)
        self.small_numel = sum(rest[:len(self.small)])
        # One float64 buffer holds, in this order, the big tensors' row results and the squares of the gathered rest,
        # and one numpy `reduceat` sums every tensor's segment of it: a call costs a fixed handful of kernel calls
        # plus one per big tensor. numpy's reduceat gives a zero-length segment the next element rather than 0 (and
        # refuses an offset at the end), so only the non-empty segments are reduced; the empty ones keep their 0.
        # The buffer is the plan's own: a fresh one per call (a few MB on a model of hundreds of small tensors) came
        # from the kernel each time and its page faults cost as much as the squares (measured).
        counts = np.array(rows + rest, dtype=np.int64)
        owners = [i for i, _ in self.big] + self._rest_owner
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        nonempty = np.flatnonzero(counts > 0)
        self._starts = starts[nonempty]
        self._owners = [owners[j] for j in nonempty.tolist()]
        self._n_rows = sum(rows)
        self._row_start = [int(starts[j]) for j in range(len(rows))]
        self._buf = torch.empty(int(counts.sum()), dtype=torch.float64)
        self._rows32 = torch.empty(self._n_rows, dtype=torch.float32)     # the float32 row dots, before the cast
        self._row_out = [self._rows32[s:s + r].view(-1, 1, 1) for s, r in zip(self._row_start, rows)]

    def __call__(self, tensors: Sequence[torch.Tensor]) -> list[float]:
        return self.with_small(tensors)[0]

    def with_small(self, tensors: Sequence[torch.Tensor]) -> tuple[list[float], torch.Tensor | None]:
        """The squared norms, and the `small` tensors (plan order) flattened into one vector of their promoted dtype
        (None when there are none). The vector is a copy, or the tensor itself when it is the only small one and has no
        big neighbour: read it, never write it."""
        if len(tensors) != self.n:
            raise ValueError(f"SqNorms: planned for {self.n} tensors, got {len(tensors)}")
        out = [0.0] * self.n
        small = None
        buf = self._buf
        if self.big:
            rows32, other = self._rows32, []
            for (i, m), s, out_rows in zip(self.big, self._row_start, self._row_out):
                t = tensors[i]
                if t.dtype == torch.float32 and t.is_contiguous():
                    # the rows as a (rows, 1, ROW) view straight off the storage: one call instead of three (a
                    # reshape, a slice, a view), which on hundreds of tensors per update is measurable
                    a = t.as_strided((m // ROW, 1, ROW), (ROW, ROW, 1))
                    torch.bmm(a, a.transpose(1, 2), out=out_rows)
                else:
                    other.append((i, m, s))
            buf[:self._n_rows].copy_(rows32)
            for i, m, s in other:      # float64 as it is; half precision in float32 (it would round at every step)
                f = tensors[i].reshape(-1)
                f = f if f.dtype == torch.float64 else f.float()
                buf[s:s + m // ROW].copy_(row_dots(f, f, m))
        if self._rest_owner:
            flat = _flatten_dense_tensors([tensors[i] for i in self.small] +
                                          [tensors[i].reshape(-1)[m:] for i, m in self.tails])
            # squared in the plan's own float64 buffer, never in place: the gather of a lone tensor is that tensor
            sq = buf[self._n_rows:]
            sq.copy_(flat)
            sq.square_()
            if self.small:
                small = flat[:self.small_numel]
        if len(self._starts):
            for owner, v in zip(self._owners, np.add.reduceat(buf.numpy(), self._starts).tolist()):
                out[owner] += v
        return out, small


def sq_norms64(tensors: Sequence[torch.Tensor]) -> list[float]:
    """`SqNorms` for a one-off list (plans and runs)."""
    return SqNorms([t.numel() for t in tensors])(tensors)


def row_dots(x: torch.Tensor, y: torch.Tensor, m: int) -> torch.Tensor:
    """The float32 dot products of the first m elements (m a multiple of ROW) of flat x and y, row by row (m // ROW)."""
    a = x[:m].view(-1, 1, ROW)
    b = a if y is x else y[:m].view(-1, 1, ROW)
    return torch.bmm(a, b.transpose(1, 2)).view(-1)


def dot64(a: torch.Tensor, b: torch.Tensor) -> float:
    """a . b over the flat tensors, accurate to ~1e-8 relative (float32 row dots, float64 sums of the rows; the
    leftover of the last row in float64)."""
    x, y = a.reshape(-1), b.reshape(-1)
    n = x.numel()
    if n != y.numel():
        raise ValueError(f"dot64: sizes differ ({n} vs {y.numel()})")
    if x.dtype != torch.float32 or y.dtype != torch.float32:
        return float(torch.dot(x.double(), y.double()))
    m = n - n % ROW
    total = float(row_dots(x, y, m).double().sum()) if m else 0.0
    if m < n:
        total += float(torch.dot(x[m:].double(), y[m:].double()))
    return total


def dot_sum64(xs: Sequence[torch.Tensor], ys: Sequence[torch.Tensor]) -> float:
    """sum_k xs[k] . ys[k] to float64 accuracy: `dot64` for large tensors, one float64 dot over all the small ones."""
    small_x, small_y, total = [], [], 0.0
    for x, y in zip(xs, ys, strict=True):
        if x.numel() >= ROWS_MIN * ROW:
            total += dot64(x, y)
        else:
            small_x.append(x.reshape(-1))
            small_y.append(y.reshape(-1))
    if small_x:
        total += float(torch.dot(torch.cat(small_x).double(), torch.cat(small_y).double()))
    return total
