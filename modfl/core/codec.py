"""The codec contract and the one home of wire bytes (docs/architecture.md, "Codecs").

A codec turns a flat float32 vector (one module's share of a message) into named tensors that travel - its payload -
and back. A message (an upload, a download, a broadcast) is a mapping name -> tensor:

* keys of modules whose codec is the identity (`none`) travel as themselves, under their state-dict key, exactly as
  without codecs (so a run without codecs is bitwise and byte-for-byte what it was);
* every other module's keys travel as one *coded group*: `@<module>/keys` (int32 indices of the keys, in order, into
  the model's travelling keys) and the codec's parts `@<module>/<part>`, over the keys' values concatenated.

`payload_bytes` is the one function that says what a message costs: the ledger, the budget stop, `modfl cost`, the file
drop's size limits and Flower's messages all count with it (or with `layout_bytes`, the same sum over a layout that a
fixed-size codec predicts exactly). Names are framing, as they always were; the key-index tensor is counted.

Codecs must be fixed-size: the layout of a vector's payload is a function of its length alone. That is what lets a
transport check a message's shapes before decoding it and `modfl cost` predict the ledger to the byte.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

import torch

from modfl.errors import UserError

GROUP = "@"          # names of a coded group's tensors start with it; state-dict keys never do
KEYS_PART = "keys"

Layout = dict[str, tuple[tuple[int, ...], torch.dtype]]


class CodecError(UserError):
    """A codec spec, or a coded message, is wrong (one line: what and how to fix it)."""


def tensor_bytes(shape: Sequence[int], dtype: torch.dtype) -> int:
    """Bytes of one travelling tensor: numel x element size (no framing)."""
    itemsize = torch.empty((), dtype=dtype).element_size()
    return int(math.prod(shape)) * itemsize


def payload_bytes(payload: Mapping[str, torch.Tensor]) -> int:
    """What a message costs on the wire: the sum of its tensors' bytes (values, scales, indices, key headers)."""
    return sum(tensor_bytes(t.shape, t.dtype) for t in payload.values())


def layout_bytes(layout: Layout) -> int:
    return sum(tensor_bytes(shape, dtype) for shape, dtype in layout.values())


class Codec(ABC):
    """Encodes a flat float32 vector. Subclasses set `name` and, where true, `stochastic` (encode draws from the
    generator it is given) and `error_feedback` (each sender keeps what it did not send and adds it next time)."""

    name: str = ""
    identity: bool = False
    stochastic: bool = False
    error_feedback: bool = False

    @abstractmethod
    def layout(self, numel: int) -> Layout:
        """The exact payload (part -> (shape, dtype)) of a vector of `numel` values."""

    @abstractmethod
    def encode(self, x: torch.Tensor, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """x: 1-D float32, finite. Returns the parts of `layout(x.numel())`."""

    @abstractmethod
    def decode(self, parts: Mapping[str, torch.Tensor], numel: int) -> torch.Tensor:
        """The 1-D float32 vector the receiver applies. `parts` match `layout(numel)` (checked by the caller); a
        codec checks what a layout cannot say (indices in range) and raises CodecError."""

    def lossless_for(self, dtype: torch.dtype) -> bool:
        """True when encode/decode returns tensors of `dtype` unchanged."""
        return False

    def spec(self) -> str:
        """The canonical spec text (what `--codec` takes, recorded in the run)."""
        return self.name + ("+ef" if self.error_feedback and not getattr(self, "_ef_default", False) else "")


class Identity(Codec):
    """`none`: keys travel as themselves (no coded group)."""
    name = "none"
    identity = True

    def layout(self, numel: int) -> Layout:
        return {"values": ((numel,), torch.float32)}

    def encode(self, x, generator=None):
        return {"values": x}

    def decode(self, parts, numel):
        return parts["values"]

    def lossless_for(self, dtype):
        return True


NONE = Identity()


@dataclass(frozen=True)
class CodecMap:
    """The codec of each module for one direction: `default` for modules not named in `modules`."""
    default: Codec = NONE
    modules: Mapping[str, Codec] = field(default_factory=dict)

    def of(self, module: str) -> Codec:
        return self.modules.get(module, self.default)

    @property
    def active(self) -> bool:
        return not (self.default.identity and all(c.identity for c in self.modules.values()))

    def spec(self) -> str:
        parts = [] if self.default.identity and self.modules else [self.default.spec()]
        parts += [f"{m}={c.spec()}" for m, c in self.modules.items()]
        return ",".join(parts)

    def coded(self, modules: Iterable[str]) -> bool:
        return any(not self.of(m).identity for m in modules)


@dataclass(frozen=True)
class FocusPolicy:
    """`focus:HI/LO`, a module-aware uplink policy: a phase that trains a strict subset of the modules - the
    slow-converging modules M~ an adaptive method picked for its second phase - uploads them with HI (more bits); a
    phase that trains every module uploads with LO. Both sides know which modules a phase trains, so the choice
    needs no message of its own."""
    hi: CodecMap
    lo: CodecMap

    def uplink(self, trained: Iterable[str], modules: Iterable[str]) -> CodecMap:
        return self.hi if set(trained) < set(modules) else self.lo

    def spec(self) -> str:
        return f"focus:{self.hi.spec()}/{self.lo.spec()}"


@dataclass(frozen=True)
class Codecs:
    """A run's codecs: uplink (or a policy choosing it per phase) and downlink."""
    up: CodecMap = field(default_factory=CodecMap)
    down: CodecMap = field(default_factory=CodecMap)
    policy: FocusPolicy | None = None

    @property
    def active(self) -> bool:
        return self.up.active or self.down.active or self.policy is not None

    def uplink(self, trained: Iterable[str], modules: Iterable[str]) -> CodecMap:
        return self.policy.uplink(trained, modules) if self.policy is not None else self.up

    def uplinks(self) -> tuple[CodecMap, ...]:
        return (self.policy.hi, self.policy.lo) if self.policy is not None else (self.up,)


def group_name(module: str, part: str) -> str:
    return f"{GROUP}{module}/{part}"


def module_of_name(name: str, key_module: Mapping[str, str]) -> str:
    """The module a message tensor belongs to (ledger rows): its key's, or its coded group's."""
    if name.startswith(GROUP):
        return name[len(GROUP):].split("/", 1)[0]
    return key_module[name]


def by_module(keys: Iterable[str], key_module: Mapping[str, str]) -> dict[str, list[str]]:
    """Keys grouped by module, each group in the given order, groups in order of first appearance."""
    out: dict[str, list[str]] = {}
    for k in keys:
        out.setdefault(key_module[k], []).append(k)
    return out


def flat(tensors: Sequence[torch.Tensor]) -> torch.Tensor:
    return torch.cat([t.detach().reshape(-1).to(torch.float32) for t in tensors])


def split_like(vec: torch.Tensor, like: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    """`vec` cut into tensors of the shapes and dtypes of `like` (the receiver's copies)."""
    parts = vec.split([t.numel() for t in like])
    return [p.view(t.shape).to(t.dtype) for p, t in zip(parts, like)]


def expected_layout(keys: Sequence[str], key_module: Mapping[str, str], shapes: Mapping[str, torch.Size | tuple],
                    dtypes: Mapping[str, torch.dtype], codecs: CodecMap) -> Layout:
    """The exact message a sender of `keys` (in that order) produces: what a transport checks before decoding and
    what `modfl cost` sums."""
    out: Layout = {}
    for mod, ks in by_module(keys, key_module).items():
        codec = codecs.of(mod)
        if codec.identity:
            out.update({k: (tuple(shapes[k]), dtypes[k]) for k in ks})
            continue
        out[group_name(mod, KEYS_PART)] = ((len(ks),), torch.int32)
        numel = sum(math.prod(shapes[k]) for k in ks)
        out.update({group_name(mod, p): lay for p, lay in codec.layout(numel).items()})
    return out


def check_layout(payload: Mapping[str, torch.Tensor], layout: Layout, who: str) -> None:
    """Refuse a message whose names, shapes or dtypes are not exactly `layout` (before anything is decoded)."""
    missing = [n for n in layout if n not in payload]
    extra = [n for n in payload if n not in layout]
    if missing or extra:
        raise CodecError(f"{who}: message tensors do not match the phase and codec (missing {missing[:3]}, "
                         f"unexpected {extra[:3]})")
    for n, (shape, dtype) in layout.items():
        t = payload[n]
        if tuple(t.shape) != tuple(shape) or t.dtype != dtype:
            raise CodecError(f"{who}: {n} has shape {tuple(t.shape)} and dtype {t.dtype}, expected {tuple(shape)} "
                             f"{dtype}")
