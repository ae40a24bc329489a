"""`int8`: blockwise absmax quantisation, 1 byte per value plus one float32 scale per block of 256 values.

Per block b: s_b = max|x_i| / 127, q_i = round(x_i / s_b) clamped to [-127, 127] (deterministic: round half to even,
|x - q s| <= s/2), or q_i = floor(x_i / s_b + u_i) with u_i ~ U[0, 1) (`int8:stochastic`: unbiased, |x - q s| < s).
A block of zeros has s = 0 and decodes to zeros.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from modfl.core.codec import Codec, CodecError
from modfl.core.plugins import CodecSpec

BLOCK = 256


def blocks(numel: int) -> int:
    return -(-numel // BLOCK)


class Int8(Codec):
    name = "int8"

    def __init__(self, stochastic: bool = False, error_feedback: bool = False):
        self.stochastic, self.error_feedback = stochastic, error_feedback

    def layout(self, numel):
        return {"q": ((numel,), torch.int8), "scale": ((blocks(numel),), torch.float32)}

    def encode(self, x, generator=None):
        n = x.numel()
        xb = F.pad(x, (0, blocks(n) * BLOCK - n)).view(-1, BLOCK)
        scale = xb.abs().amax(dim=1) / 127.0
        inv = torch.where(scale > 0, 1.0 / scale, torch.zeros_like(scale))
        y = xb * inv[:, None]
        if self.stochastic:
            u = torch.rand(y.shape, generator=generator, dtype=y.dtype)
            q = torch.floor(y + u)
        else:
            q = torch.round(y)
        q = q.clamp_(-127, 127).to(torch.int8).view(-1)[:n]
        return {"q": q.clone(), "scale": scale}

    def decode(self, parts, numel):
        q, scale = parts["q"], parts["scale"]
        if not torch.isfinite(scale).all() or (scale < 0).any():
            raise CodecError("int8: scales must be finite and >= 0")
        # one pass: int8 x float32 promotes q exactly, so this is q.float() * s without the intermediate copies
        out = torch.empty(numel, dtype=torch.float32)
        full = numel // BLOCK
        if full:
            torch.mul(q[: full * BLOCK].view(full, BLOCK), scale[:full, None], out=out[: full * BLOCK].view(full, BLOCK))
        if numel > full * BLOCK:
            torch.mul(q[full * BLOCK:], scale[full], out=out[full * BLOCK:])
        return out

    def spec(self):
        return "int8" + (":stochastic" if self.stochastic else "") + ("+ef" if self.error_feedback else "")


def _int8(arg=None, error_feedback=None):
    if arg not in (None, "stochastic", "nearest"):
        raise CodecError(f"codec int8 takes 'stochastic' or 'nearest' (got int8:{arg}); e.g. --codec int8:stochastic")
    return Int8(stochastic=arg == "stochastic", error_feedback=bool(error_feedback))


PLUGIN = CodecSpec("int8", f"blockwise absmax int8 (1 byte per value + a float32 scale per {BLOCK} values)", _int8,
                   arg_help="nearest (default) or stochastic rounding")
