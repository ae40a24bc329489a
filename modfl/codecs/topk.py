"""`topk:F`: the k = ceil(F x n) entries of a module's update largest in magnitude, as int32 indices (ascending) and
float32 values, 8 bytes per kept entry; with error feedback by default (each sender keeps the entries it did not
send and adds them next time; `topk:F-ef` turns it off)."""

from __future__ import annotations

import math

import torch

from modfl.core.codec import Codec, CodecError
from modfl.core.plugins import CodecSpec


def kept(numel: int, fraction: float) -> int:
    """k for a vector of `numel`: ceil(fraction x numel), at least 1, at most numel."""
    return min(numel, max(1, math.ceil(fraction * numel - 1e-9)))


class TopK(Codec):
    name = "topk"

    def __init__(self, fraction: float, error_feedback: bool = True):
        self.fraction, self.error_feedback = fraction, error_feedback

    def layout(self, numel):
        k = kept(numel, self.fraction)
        return {"idx": ((k,), torch.int32), "val": ((k,), torch.float32)}

    def encode(self, x, generator=None):
        k = kept(x.numel(), self.fraction)
        idx = torch.topk(x.abs(), k, sorted=False).indices.sort().values
        return {"idx": idx.to(torch.int32), "val": x[idx].clone()}

    def decode(self, parts, numel):
        idx = parts["idx"].to(torch.int64)
        if idx.numel() and (idx[0] < 0 or idx[-1] >= numel or (idx.numel() > 1 and not bool((idx[1:] > idx[:-1]).all()))):
            raise CodecError("topk: indices must be strictly increasing and inside the module")
        out = torch.zeros(numel, dtype=torch.float32)
        out[idx] = parts["val"].to(torch.float32)
        return out

    def spec(self):
        return f"topk:{self.fraction:g}" + ("" if self.error_feedback else "-ef")


def _topk(arg=None, error_feedback=None):
    try:
        fraction = float(arg) if arg is not None else math.nan
    except ValueError:
        fraction = math.nan
    if not 0.0 < fraction <= 1.0:
        raise CodecError(f"codec topk needs the fraction of entries kept, 0 < F <= 1 (got {arg!r}); e.g. "
                         "--codec topk:0.01")
    return TopK(fraction, error_feedback=True if error_feedback is None else error_feedback)


PLUGIN = CodecSpec("topk", "the largest-magnitude fraction of each module's entries (indices + values), with "
                   "error feedback", _topk, arg_help="the fraction kept, 0 < F <= 1 (topk:0.01 keeps 1 %)")
