"""`none`, `fp16` and `bf16`: the identity and casts to 16-bit floats (2 bytes per value, no header)."""

from __future__ import annotations

import torch

from modfl.core.codec import NONE, Codec, CodecError
from modfl.core.plugins import CodecSpec


class Cast(Codec):
    """Values cast to a narrower float type. fp16 refuses values beyond its range (±65504) rather than sending
    infinities; bf16 has float32's range."""

    def __init__(self, name: str, dtype: torch.dtype, error_feedback: bool = False):
        self.name, self.dtype, self.error_feedback = name, dtype, error_feedback

    def layout(self, numel):
        return {"values": ((numel,), self.dtype)}

    def encode(self, x, generator=None):
        out = x.to(self.dtype)
        if not torch.isfinite(out).all():
            big = float(x.abs().max())
            raise CodecError(f"codec {self.name}: a value ({big:.3g}) is outside {self.dtype}'s range; use bf16 or "
                             "int8 for this module")
        return {"values": out}

    def decode(self, parts, numel):
        return parts["values"].to(torch.float32)

    def lossless_for(self, dtype):
        return dtype == self.dtype

    def spec(self):
        return self.name + ("+ef" if self.error_feedback else "")


def _no_arg(name: str, arg: str | None) -> None:
    if arg is not None:
        raise CodecError(f"codec {name} takes no argument (got {name}:{arg}); write --codec {name}")


def _fp16(arg=None, error_feedback=None):
    _no_arg("fp16", arg)
    return Cast("fp16", torch.float16, bool(error_feedback))


def _bf16(arg=None, error_feedback=None):
    _no_arg("bf16", arg)
    return Cast("bf16", torch.bfloat16, bool(error_feedback))


def _none(arg=None, error_feedback=None):
    _no_arg("none", arg)
    if error_feedback:
        raise CodecError("codec none sends everything; error feedback (+ef) means nothing for it")
    return NONE


NONE_PLUGIN = CodecSpec("none", "every value as it is (float32: 4 bytes per value)", _none)
FP16_PLUGIN = CodecSpec("fp16", "IEEE half precision, 2 bytes per value (lossless for float16 tensors)", _fp16)
BF16_PLUGIN = CodecSpec("bf16", "bfloat16, 2 bytes per value (float32's range, 8 bits of mantissa)", _bf16)
