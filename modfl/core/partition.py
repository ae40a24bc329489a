"""ModulePartition: a model's ordered, named modules, each a set of state-dict key prefixes.

The partition is what module-wise strategies reason about: module names are user-visible (`--modules view,grasp_head`),
indices are 1-based in partition order (the paper's `m35` notation), and every state-dict key must belong to exactly one
module, so "upload module m" always moves a well-defined set of tensors.

Buffer rule (docs/architecture.md, section "Buffers"): floating-point tensors (parameters and BatchNorm running
statistics) travel and are averaged with their module; integer tensors (`num_batches_tracked`) never travel: each client
keeps its own counter and the server's copy is left as is. They are still assigned to a module (coverage is checked for
every key) but `travelling_keys` omits them.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import torch

from modfl.errors import PartitionError, ConfigError


def is_travelling(t: torch.Tensor) -> bool:
    """A tensor is exchanged and averaged iff it is floating point (integer buffers stay local)."""
    return t.is_floating_point()


def parameter_keys(model: torch.nn.Module) -> frozenset[str]:
    """The state-dict keys of a model's parameters (shared ones under every name they have in the state dict); the
    other keys are buffers (docs/architecture.md, "The math" and "Buffers")."""
    return frozenset(n for n, _ in model.named_parameters(remove_duplicate=False))


@dataclass(frozen=True)
class Module:
    name: str
    prefixes: tuple[str, ...]

    def owns(self, key: str) -> bool:
        return any(key.startswith(p) for p in self.prefixes)


class ModulePartition:
    """Ordered named modules defined by state-dict key prefixes."""

    def __init__(self, modules: Sequence[Module]):
        if not modules:
            raise PartitionError("a partition needs at least one module")
        names = [m.name for m in modules]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise PartitionError(f"partition has duplicate module names: {', '.join(dup)}")
        for m in modules:
            if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_.-]*", m.name):
                raise PartitionError(f"module name {m.name!r} must be an identifier (letters, digits, _ . -)")
            if not m.prefixes:
                raise PartitionError(f"module {m.name!r} has no key prefixes")
        self.modules: tuple[Module, ...] = tuple(modules)
        self._by_name = {m.name: m for m in self.modules}

    # -- construction -----------------------------------------------------------------------------------------------
    @classmethod
    def from_prefixes(cls, spec: Iterable[tuple[str, str | Sequence[str]]] | Mapping[str, str | Sequence[str]]):
        items = spec.items() if isinstance(spec, Mapping) else spec
        mods = []
        for name, prefixes in items:
            if isinstance(prefixes, str):
                prefixes = (prefixes,)
            mods.append(Module(str(name), tuple(prefixes)))
        return cls(mods)

    def to_json(self) -> str:
        return json.dumps([{"name": m.name, "prefixes": list(m.prefixes)} for m in self.modules], separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str) -> "ModulePartition":
        try:
            data = json.loads(text)
            return cls([Module(d["name"], tuple(d["prefixes"])) for d in data])
        except (ValueError, KeyError, TypeError) as e:
            raise PartitionError(f"stored partition is malformed ({e}); the checkpoint is damaged") from None

    def __eq__(self, other) -> bool:
        return isinstance(other, ModulePartition) and self.modules == other.modules

    def __repr__(self) -> str:
        return f"ModulePartition({', '.join(m.name for m in self.modules)})"

    # -- names and indices --------------------------------------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        return tuple(m.name for m in self.modules)

    def __len__(self) -> int:
        return len(self.modules)

    def index(self, name: str) -> int:
        """1-based index of a module (the paper's m-notation)."""
        return self.names.index(name) + 1

    def resolve(self, spec: str | Sequence[str | int]) -> tuple[str, ...]:
        """Turn a user's module selection into module names in partition order.

        Accepts the paper's digit notation (`35`, `m35`), comma lists of indices (`3,5`) or names (`view,grasp_head`), or a
        sequence of names / 1-based ints. Duplicates are an error; the result is ordered by partition order.
        """
        names = self.names
        if isinstance(spec, str):
            s = spec.strip()
            if not s:
                raise ConfigError("empty module selection; give indices like 35 or names like " + ",".join(names[:2]))
            body = s[1:] if re.fullmatch(r"m\d+", s) else s
            if re.fullmatch(r"\d+", body) and len(names) <= 9:
                items: list[str | int] = [int(ch) for ch in body]
            else:
                items = [p.strip() for p in s.split(",") if p.strip()]
                items = [int(p) if re.fullmatch(r"\d+", p) else p for p in items]
        else:
            items = list(spec)
        picked: list[str] = []
        for it in items:
            if isinstance(it, int):
                if not 1 <= it <= len(names):
                    raise ConfigError(
                        f"module index {it} is out of range; this model has modules 1..{len(names)}: "
                        + ", ".join(f"{i + 1}={n}" for i, n in enumerate(names)))
                name = names[it - 1]
            else:
                if it not in self._by_name:
                    raise ConfigError(f"unknown module {it!r}; known modules: {', '.join(names)}")
                name = it
            if name in picked:
                raise ConfigError(f"module {name!r} is selected twice in {spec!r}")
            picked.append(name)
        return tuple(n for n in names if n in picked)

    def notation(self, selected: Iterable[str]) -> str:
        """The paper's m-notation for a module set (`m35`); comma form when the model has more than 9 modules."""
        idx = sorted(self.index(n) for n in selected)
        if len(self.names) <= 9:
            return "m" + "".join(str(i) for i in idx)
        return "m" + ",".join(str(i) for i in idx)

    # -- keys -----------------------------------------------------------------------------------------------------------
    def assign(self, keys: Iterable[str]) -> dict[str, list[str]]:
        """Map every key to its module; raises PartitionError naming orphan or doubly-claimed keys."""
        out: dict[str, list[str]] = {m.name: [] for m in self.modules}
        orphans, doubles = [], []
        for k in keys:
            owners = [m.name for m in self.modules if m.owns(k)]
            if not owners:
                orphans.append(k)
            elif len(owners) > 1:
                doubles.append(f"{k} ({' and '.join(owners)})")
            else:
                out[owners[0]].append(k)
        msgs = []
        if orphans:
            msgs.append(f"{len(orphans)} key(s) belong to no module: {_short(orphans)}")
        if doubles:
            msgs.append(f"{len(doubles)} key(s) are claimed by several modules: {_short(doubles)}")
        if msgs:
            raise PartitionError("invalid module partition: " + "; ".join(msgs))
        return out

    def validate(self, keys: Iterable[str]) -> None:
        self.assign(keys)

    def keys_of(self, state: Mapping[str, torch.Tensor], modules: Iterable[str], travelling_only: bool = True) -> list[str]:
        """State-dict keys (in state-dict order) of the given modules; integer buffers are skipped unless asked."""
        wanted = [self._by_name[n] for n in modules]
        return [k for k, v in state.items()
                if any(m.owns(k) for m in wanted) and (not travelling_only or is_travelling(v))]

    def module_of(self, key: str) -> str:
        for m in self.modules:
            if m.owns(key):
                return m.name
        raise PartitionError(f"key {key!r} belongs to no module")

    def sizes(self, state: Mapping[str, torch.Tensor], param_keys: Iterable[str]) -> list[dict]:
        """Per module: index, name, parameters (elements of the keys in `param_keys`: the model's parameters),
        buffers (elements of the other travelling tensors: floating-point buffers such as BatchNorm statistics),
        bytes (all travelling bytes) and tensors (travelling tensors)."""
        params = set(param_keys)
        assigned = self.assign(state.keys())
        rows = []
        for i, m in enumerate(self.modules, start=1):
            ks = [k for k in assigned[m.name] if is_travelling(state[k])]
            rows.append({
                "index": i,
                "module": m.name,
                "parameters": int(sum(state[k].numel() for k in ks if k in params)),
                "buffers": int(sum(state[k].numel() for k in ks if k not in params)),
                "bytes": int(sum(state[k].numel() * state[k].element_size() for k in ks)),
                "tensors": len(ks),
            })
        return rows

    def module_bytes(self, state: Mapping[str, torch.Tensor]) -> dict[str, int]:
        return {r["module"]: r["bytes"] for r in self.sizes(state, ())}


def _short(items: list[str], n: int = 5) -> str:
    s = ", ".join(items[:n])
    return s + (f", ... (+{len(items) - n} more)" if len(items) > n else "")
