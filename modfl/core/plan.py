"""Turning a strategy's decisions into tensors and bytes: the one place that does it.

`build_context` is the only constructor of the `StrategyContext` (the federation loop, `modfl cost`, the test kit and
the file-drop server all call it), and `plan_phase` the only function that turns a `Phase` into the keys that go down,
train, go up and are broadcast, and into their bytes. It validates the phase first, so a strategy that names an unknown
module, key or client fails before anything is sent or trained, with a message that says what to fix
(docs/architecture.md, "A round").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import torch

from modfl.core.partition import ModulePartition, is_travelling
from modfl.core.strategy import Phase, StrategyContext
from modfl.errors import UserError

MODULE_FIELDS = ("train", "upload", "download", "broadcast_after")
KEY_FIELDS = ("train_keys", "upload_keys", "download_keys", "broadcast_keys")
WEIGHTINGS = ("samples", "uniform")


class PhaseError(UserError):
    """A phase a strategy returned cannot run; `problems` lists every reason (the message shows the first ones)."""

    def __init__(self, problems: Sequence[str]):
        self.problems = list(problems)
        more = f" (and {len(self.problems) - 1} more problem(s))" if len(self.problems) > 1 else ""
        super().__init__(self.problems[0] + more)


def build_context(partition: ModulePartition, state: Mapping[str, torch.Tensor], num_clients: int,
                  client_samples: Mapping[int, int], rounds: int, local_epochs: int, seed: int) -> StrategyContext:
    """The facts a strategy may use, from the model's partition and a state dict of the model (only shapes, dtypes
    and which tensors travel are read)."""
    partition.validate(state.keys())
    key_module = {k: partition.module_of(k) for k, v in state.items() if is_travelling(v)}
    key_bytes = {k: state[k].numel() * state[k].element_size() for k in key_module}
    module_bytes = {m: 0 for m in partition.names}
    for k, b in key_bytes.items():
        module_bytes[key_module[k]] += b
    return StrategyContext(partition=partition, module_bytes=module_bytes, key_bytes=key_bytes, key_module=key_module,
                           num_clients=num_clients, client_samples=client_samples, rounds=rounds,
                           local_epochs=local_epochs, seed=seed,
                           key_shapes={k: tuple(state[k].shape) for k in key_module})


@dataclass(frozen=True)
class PhasePlan:
    """A validated phase: who takes part, which travelling keys move in each direction, and the bytes per client."""
    phase: Phase
    clients: tuple[int, ...]
    download: tuple[str, ...]              # sent to each participant before training
    train: tuple[str, ...] | None          # explicit trainable keys (FedLAMA-style), or None: the modules in `trained`
    trained: tuple[str, ...]               # modules that train (partition order)
    upload: tuple[str, ...]
    uploaded: tuple[str, ...]              # modules with an uploaded key (partition order)
    broadcast: tuple[str, ...]             # sent to each participant after aggregation
    bytes_down_each: int                   # download + broadcast, per participant
    bytes_up_each: int
    warnings: tuple[str, ...] = ()         # legal but suspicious (the test kit reports them)

    @property
    def bytes_down(self) -> int:
        return len(self.clients) * self.bytes_down_each

    @property
    def bytes_up(self) -> int:
        return len(self.clients) * self.bytes_up_each

    @property
    def bytes_total(self) -> int:
        return self.bytes_down + self.bytes_up



def _short(items: Sequence, n: int = 4) -> str:
    items = list(items)
    text = ", ".join(map(str, items[:n]))
    return text + (f" and {len(items) - n} more" if len(items) > n else "")


def plan_phase(ctx: StrategyContext, phase: Phase, where: str = "") -> PhasePlan:
    """Validate `phase` against the model and federation in `ctx` and resolve it; PhaseError lists what is wrong."""
    where = where or "strategy"
    if not isinstance(phase, Phase):
        raise PhaseError([f"{where} returned {type(phase).__name__}; it must return a modfl.core.strategy.Phase "
                          "(or None to end the round)"])
    label = f"{where}: phase {phase.name!r}"
    fatal: list[str] = []
    warnings: list[str] = []
    if not isinstance(phase.name, str) or not phase.name:
        fatal.append(f"{where}: phase name {phase.name!r} must be a non-empty string")
    _check_module_fields(ctx, phase, label, fatal, warnings)
    _check_key_fields(ctx, phase, label, fatal, warnings)
    if isinstance(phase.local_epochs, bool) or not isinstance(phase.local_epochs, int) or phase.local_epochs < 1:
        fatal.append(f"{label} has local_epochs={phase.local_epochs!r}; it must be an int >= 1")
    if phase.weighting not in WEIGHTINGS:
        fatal.append(f"{label} has weighting={phase.weighting!r}; use 'samples' or 'uniform'")
    clients = _check_clients(ctx, phase, label, fatal)
    if fatal:
        raise PhaseError(fatal)
    return _resolve(ctx, phase, label, clients, warnings)


def _check_module_fields(ctx: StrategyContext, phase: Phase, label: str, fatal: list[str],
                         warnings: list[str]) -> None:
    names = ctx.partition.names
    for fld in MODULE_FIELDS:
        val = getattr(phase, fld)
        if isinstance(val, str):
            fatal.append(f"{label} has {fld}={val!r}, a string; give a tuple of module names, e.g. ({val!r},)")
            continue
        if not isinstance(val, (tuple, list)):
            fatal.append(f"{label} has {fld} of type {type(val).__name__}; give a tuple of module names")
            continue
        unknown = [m for m in val if m not in names]
        if unknown:
            fatal.append(f"{label} names unknown module(s) in {fld}: {_short(unknown)}; this model's modules are "
                         f"{', '.join(names)}")
        dup = sorted({str(m) for m in val if list(val).count(m) > 1})
        if dup:
            warnings.append(f"{label} lists module(s) {', '.join(dup)} twice in {fld}")


def _check_key_fields(ctx: StrategyContext, phase: Phase, label: str, fatal: list[str], warnings: list[str]) -> None:
    for fld in KEY_FIELDS:
        val = getattr(phase, fld)
        if val is None:
            continue
        if isinstance(val, str) or not isinstance(val, (tuple, list)):
            fatal.append(f"{label} has {fld}={val!r}; give None or a tuple of state-dict keys")
            continue
        bad = [k for k in val if k not in ctx.key_module]
        if bad:
            fatal.append(f"{label} names unknown or integer (non-travelling) keys in {fld}: {_short(bad)}")
        if len(set(val)) != len(val):
            warnings.append(f"{label} lists some keys twice in {fld}")


def _check_clients(ctx: StrategyContext, phase: Phase, label: str, fatal: list[str]):
    """The phase's participants (every client when it names none); a bad list adds to `fatal`."""
    n = ctx.num_clients
    clients = tuple(range(n)) if phase.clients is None else phase.clients
    if phase.clients is not None:
        if isinstance(clients, (str, bytes)) or not isinstance(clients, (tuple, list)) or not clients:
            fatal.append(f"{label} has clients={phase.clients!r}; give None (every client) or a non-empty tuple of "
                         "client ids")
        else:
            bad = [c for c in clients if isinstance(c, bool) or not isinstance(c, int) or not 0 <= c < n]
            if bad or len(set(clients)) != len(clients):
                fatal.append(f"{label} has clients={tuple(clients)!r}; ids must be distinct ints in 0..{n - 1}")
    return clients


def _resolve(ctx: StrategyContext, phase: Phase, label: str, clients, warnings: list[str]) -> PhasePlan:
    """The plan of a validated phase: its keys per direction and their bytes (`warnings` gains the suspicious)."""
    names = ctx.partition.names

    def keys(modules, explicit) -> tuple[str, ...]:
        if explicit is not None:
            return tuple(dict.fromkeys(explicit))
        wanted = set(modules)
        return tuple(k for k, m in ctx.key_module.items() if m in wanted)

    down = keys(phase.download, phase.download_keys)
    up = keys(phase.upload, phase.upload_keys)
    bc = keys(phase.broadcast_after, phase.broadcast_keys)
    if phase.train_keys is not None:
        train_keys = tuple(dict.fromkeys(phase.train_keys))
        trained_set = {ctx.key_module[k] for k in train_keys}
    else:
        train_keys = None
        trained_set = set(phase.train)
    trained = tuple(m for m in names if m in trained_set)
    idle = [m for m in names if m in {ctx.key_module[k] for k in up} - trained_set]
    if idle:
        warnings.append(f"{label} uploads module(s) it does not train: {', '.join(idle)}; their update is exactly "
                        "zero, so the bytes carry nothing - add them to train or drop them from upload")
    if phase.similarity and not up:
        warnings.append(f"{label} asks for similarity but uploads nothing; S_m needs uploaded updates")

    def nbytes(ks) -> int:
        return int(sum(ctx.key_bytes[k] for k in ks))

    up_mods = {ctx.key_module[k] for k in up}
    return PhasePlan(phase=phase, clients=tuple(sorted(clients)), download=down, train=train_keys, trained=trained,
                     upload=up, uploaded=tuple(m for m in names if m in up_mods), broadcast=bc,
                     bytes_down_each=nbytes(down) + nbytes(bc), bytes_up_each=nbytes(up), warnings=tuple(warnings))
