"""The aggregation seam: the rule that turns a phase's accepted updates into the global change (docs/architecture.md,
"Robust aggregation"; docs/plugins.md, "Aggregators").

A rule is an `Aggregator` found through the `modfl.aggregators` entry points (`AggregatorSpec` in core/plugins.py).
The federation asks it, once per phase, for an aggregation over exactly the keys the phase uploads (grouped into
modules, FedLAMA's per-tensor keys included); it streams every accepted, decoded update into it in ascending client-id
order (`add`) and takes an `AggregateResult` at the end (`finalize`): the change applied, S_m against that change,
the weights used and the per-key moments FedLAMA reads. The default, `mean`, *is* the `UpdateAccumulator` (the
sample-weighted streaming mean, O(|w|) memory whatever n), so a run without `--aggregate` is bitwise the run it was.

Every rule gets its input through the accumulator's own checks (`check_update`, `check_finite`): a NaN/Inf, a wrong
key, shape or dtype is refused before any rule sees it. A rule that must hold every update of a phase says so
(`holds_updates`); `check_phase` refuses a phase whose n x update bytes would not fit, before anything is sent.

    SPEC := NAME [":" ARG]        e.g. "mean", "median", "trimmed:0.1", "krum:1", "clip:5", "clip:median*2:module"
"""

from __future__ import annotations

from typing import Collection, Mapping, Protocol, Sequence

import torch

from modfl.core import plugins
from modfl.core.accumulator import AggregateResult, UpdateAccumulator
from modfl.core.checks import mem_available
from modfl.errors import PluginError, UserError

#: a held rule may take this share of the memory available when the phase starts
HOLD_SHARE = 0.8


class AggregatorError(UserError):
    """A bad `--aggregate` spec, or a phase a rule cannot aggregate (too few clients, too little memory)."""


class Aggregation(Protocol):
    """One phase's aggregation: `add` each accepted update in ascending client-id order, then `finalize` once."""

    def add(self, client_id: int, num_samples: int, update: Mapping[str, torch.Tensor]) -> None: ...

    def finalize(self) -> AggregateResult: ...


class Aggregator:
    """The default rule: the sample-weighted (or the phase's uniform) streaming mean, `UpdateAccumulator`.

    Subclasses override `start` (and `spec`, and, for a rule that needs all updates at once, `holds_updates`;
    `min_clients` when it needs more than one participant)."""

    name = "mean"
    #: True: the rule keeps every update of the phase (n x the update's float32 bytes), checked before the phase
    holds_updates = False

    def spec(self) -> str:
        """The text that names this rule, as `--aggregate` takes it."""
        return self.name

    def min_clients(self) -> int:
        """The fewest participants a phase may have for this rule."""
        return 1

    def start(self, modules: Mapping[str, Sequence[str]], template: Mapping[str, torch.Tensor], *, similarity: bool,
              weighting: str, similarity_keys: Collection[str] | None, clients: int) -> Aggregation:
        """An aggregation over `modules` (module -> its uploaded keys) for at most `clients` updates."""
        return UpdateAccumulator(modules, template, similarity=similarity, weighting=weighting,
                                 similarity_keys=similarity_keys)


MEAN = Aggregator()


def hold_bytes(clients: int, template: Mapping[str, torch.Tensor], keys: Sequence[str]) -> int:
    """What a rule that holds every update keeps for a phase: n x the uploaded keys' elements x 4 bytes."""
    return clients * 4 * sum(template[k].numel() for k in keys)


def check_phase(agg: Aggregator, clients: int, template: Mapping[str, torch.Tensor], keys: Sequence[str],
                where: str, available: int | None = None) -> None:
    """Refuse, in one line and before anything is sent, a phase this rule cannot aggregate: fewer participants than
    it needs, or (a rule that holds the updates) more memory than `HOLD_SHARE` of what is available now."""
    if clients < agg.min_clients():
        raise AggregatorError(f"{where}: --aggregate {agg.spec()} needs at least {agg.min_clients()} participants per "
                              f"phase, this phase has {clients}; use more --clients or another rule")
    if not agg.holds_updates or not keys:
        return
    need = hold_bytes(clients, template, keys)
    available = mem_available() if available is None else available
    if available is not None and need > HOLD_SHARE * available:
        raise AggregatorError(
            f"{where}: --aggregate {agg.spec()} holds every update of the phase, {clients} x "
            f"{need / clients / 1e9:.3f} GB = {need / 1e9:.2f} GB, more than {HOLD_SHARE:.0%} of the "
            f"{available / 1e9:.2f} GB available; use a streaming rule (mean, clip:BOUND) or fewer clients")


def parse_aggregator(text: str | None, where: str = "--aggregate") -> Aggregator:
    """The rule a spec names (None or "" is the mean); an unknown name or bad argument is one line."""
    body = (text or "").strip() or "mean"
    name, sep, arg = body.partition(":")
    try:
        spec = plugins.load("aggregators", name)
    except PluginError as e:
        raise AggregatorError(f"{where}: {e}") from None
    try:
        agg = spec.factory(arg if sep else None)
    except AggregatorError as e:
        raise AggregatorError(f"{where} {body}: {e}") from None
    if not isinstance(agg, Aggregator):
        raise PluginError(f"aggregator plugin {name} returned {type(agg).__name__}, not a "
                          "modfl.core.aggregator.Aggregator")
    return agg
