"""Codec plugins: the contract every codec must keep for the loop's accounting and decoding to be exact
(docs/plugins.md, "Codecs")."""

from __future__ import annotations

from typing import Any, Sequence

import torch

from modfl.core.codec import Codec, layout_bytes, payload_bytes
from modfl.core.plugins import CodecSpec
from modfl.testing.violation import Findings

SIZES = (1, 255, 256, 257, 4097)


def _vector(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, generator=g)
    x[:: 17] *= 30.0
    return x


def check_codec(codec: Any, sizes: Sequence[int] = SIZES) -> None:
    """A built codec. Finds: not a `modfl.core.codec.Codec`; a payload whose parts, shapes or dtypes differ from
    `layout(n)` (then `payload_bytes` and `modfl cost` would disagree with what travels); a decode that is not a
    float32 vector of n finite values; a zero vector that does not come back as zeros; a decoded vector farther from
    the input than the input is from zero (error feedback would then diverge); a deterministic codec whose two
    encodings differ, or a stochastic one that does not follow its generator; `lossless_for(dtype)` claimed but not
    kept; an empty `spec()`."""
    f = Findings(f"codec {getattr(codec, 'name', codec)!r}")
    if not isinstance(codec, Codec):
        f.add(f"a codec factory must return a modfl.core.codec.Codec, not {type(codec).__name__}")
        f.raise_if_any()
    if not isinstance(codec.spec(), str) or not codec.spec():
        f.add("spec() must return the text that names this codec (e.g. 'int8:stochastic')")
    for n in sizes:
        _check_size(codec, n, f)
    for dtype in (torch.float16, torch.bfloat16, torch.float32):
        if codec.lossless_for(dtype):
            x = _vector(300, 9).to(dtype).to(torch.float32)
            back = codec.decode(codec.encode(x, torch.Generator().manual_seed(0)), 300)
            if not torch.equal(back.to(dtype), x.to(dtype)):
                f.add(f"lossless_for({dtype}) is True but a {dtype} vector does not survive encode/decode unchanged")
    f.raise_if_any()


def _check_size(codec: Codec, n: int, f: Findings) -> None:
    x = _vector(n, n)
    parts = codec.encode(x, torch.Generator().manual_seed(1))
    lay = codec.layout(n)
    got = {p: (tuple(t.shape), t.dtype) for p, t in parts.items()}
    want = {p: (tuple(s), d) for p, (s, d) in lay.items()}
    if got != want:
        f.add(f"n={n}: encode returned parts {got}, layout({n}) says {want}; they must be the same")
        return
    if payload_bytes(parts) != layout_bytes(lay):
        f.add(f"n={n}: payload bytes differ from the layout's")
    back = codec.decode(parts, n)
    if not isinstance(back, torch.Tensor) or back.dtype != torch.float32 or tuple(back.shape) != (n,) \
            or not bool(torch.isfinite(back).all()):
        f.add(f"n={n}: decode must return a float32 vector of {n} finite values")
        return
    if float((back - x).norm()) > float(x.norm()) * (1 + 1e-6):
        f.add(f"n={n}: the decoded vector is farther from the input than zero is; error feedback would diverge")
    zero = codec.decode(codec.encode(torch.zeros(n), torch.Generator().manual_seed(2)), n)
    if bool((zero != 0).any()):
        f.add(f"n={n}: a zero update must decode to zeros")
    again = codec.encode(x, torch.Generator().manual_seed(1))
    if any(not torch.equal(parts[p], again[p]) for p in parts):
        f.add(f"n={n}: two encodings with the same generator seed differ; every transport and a resumed run must "
              "send the same bytes (draw only from the generator you are given)")


def check_codec_plugin(spec: CodecSpec, args: Sequence[str | None] = (None,)) -> None:
    """The spec and the codec each `arg` builds (e.g. `("0.01", "0.5")` for top-k)."""
    from modfl.testing.spec_checks import check_spec
    check_spec(spec)
    for arg in args:
        check_codec(spec.factory(arg, None))
