"""`clip:BOUND[:module]`: norm clipping in front of the (weighted) mean (docs/architecture.md, "Robust aggregation").

Each accepted update dw_c is scaled to min(1, B / ||dw_c||) dw_c, over the whole update (every uploaded key) or, with
`:module`, module by module, then averaged with the phase's weights exactly as the mean does (the same
`UpdateAccumulator`: S_m, weights and moments are those of the clipped updates, which is the change applied; scaling
keeps each update's direction, so its cosines are the unclipped ones). B is

- a fixed bound (`clip:5`): streaming, O(|w|) memory, and an update within the bound is passed on untouched (so a run
  where nothing is clipped is bitwise the mean's);
- a multiple of the phase's median norm (`clip:median*2`): B = K x the median of the n norms (per module with
  `:module`); that needs every norm before the first update can be scaled, so this form holds the updates.
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np
import torch

from modfl.core.accumulator import AggregateResult, UpdateAccumulator, check_finite, check_update
from modfl.core.aggregator import Aggregator, AggregatorError
from modfl.core.held import HeldUpdates
from modfl.core.numerics import SqNorms
from modfl.core.plugins import AggregatorSpec


def scale_factors(norms: Mapping[str, float], bound: Mapping[str, float] | float, per_module: bool
                  ) -> dict[str, float]:
    """The factor of each module: min(1, B / ||dw||), over the whole update unless `per_module` (then module norms
    and per-module bounds)."""
    if per_module:
        return {m: min(1.0, bound[m] / v) if v > bound[m] else 1.0 for m, v in norms.items()}
    whole = math.sqrt(sum(v * v for v in norms.values()))
    f = min(1.0, bound / whole) if whole > bound else 1.0
    return {m: f for m in norms}


def scaled(update: Mapping[str, torch.Tensor], modules: Mapping[str, list], factors: Mapping[str, float]) -> dict:
    """The update with each module's tensors times its factor (a factor of 1 passes the tensor itself)."""
    out = dict(update)
    for m, ks in modules.items():
        if factors[m] < 1.0:
            for k in ks:
                out[k] = update[k] * factors[m]
    return out


class ClipStream:
    """Fixed-bound clipping in front of an `UpdateAccumulator` (nothing held)."""

    def __init__(self, rule: "Clip", modules, template, **kw):
        self.rule = rule
        self.inner = UpdateAccumulator(modules, template, similarity=kw["similarity"], weighting=kw["weighting"],
                                       similarity_keys=kw["similarity_keys"])
        self.modules = self.inner.modules
        self.keys = self.inner.keys
        self._shape = {k: tuple(template[k].shape) for k in self.keys}
        self._dtype = {k: template[k].dtype for k in self.keys}
        self._norms = SqNorms([template[k].numel() for k in self.keys])
        self.clipped: list[int] = []

    def add(self, client_id: int, num_samples: int, update: Mapping[str, torch.Tensor]) -> None:
        check_update(client_id, num_samples, update, self.keys, self._shape, self._dtype)
        sq = dict(zip(self.keys, self._norms([update[k] for k in self.keys])))
        check_finite(client_id, self.keys, sq)
        norms = {m: math.sqrt(sum(sq[k] for k in ks)) for m, ks in self.modules.items()}
        bound = self.rule.bound if not self.rule.per_module else {m: self.rule.bound for m in norms}
        factors = scale_factors(norms, bound, self.rule.per_module)
        if min(factors.values()) < 1.0:
            self.clipped.append(client_id)
        self.inner.add(client_id, num_samples, scaled(update, self.modules, factors))

    def finalize(self) -> AggregateResult:
        res = self.inner.finalize()
        res.info = {"bound": self.rule.bound, "clipped": list(self.clipped)}
        return res


class ClipHeld(HeldUpdates):
    """Clipping at K x the phase's median norm: the updates are held until every norm is known."""

    def __init__(self, rule: "Clip", modules, template, **kw):
        super().__init__(modules, template, **kw)
        self.rule, self._kw, self._template = rule, kw, template

    def finalize(self) -> AggregateResult:
        rows = self.held()
        norms = [self.module_norms(i) for i in range(self.count)]
        if self.rule.per_module:
            bound = {m: self.rule.multiple * float(np.median([nm[m] for nm in norms])) for m in self.modules}
        else:
            bound = self.rule.multiple * float(np.median([math.sqrt(sum(v * v for v in nm.values())) for nm in norms]))
        acc = UpdateAccumulator(self.modules, self._template, similarity=self.similarity, weighting=self.weighting,
                                similarity_keys=self._kw["similarity_keys"])
        clipped = []
        for i, cid in enumerate(self.ids):
            factors = scale_factors(norms[i], bound, self.rule.per_module)
            if min(factors.values()) < 1.0:
                clipped.append(cid)
            update = {k: v if v.dtype == self.dtype[k] else v.to(self.dtype[k])
                      for k, v in self.as_update(rows[i]).items()}
            acc.add(cid, self.samples[i], scaled(update, self.modules, factors))
        res = acc.finalize()
        res.info = {"bound": bound, "clipped": clipped}
        return res


class Clip(Aggregator):
    name = "clip"

    def __init__(self, bound: float | None, multiple: float | None, per_module: bool, text: str):
        self.bound, self.multiple, self.per_module, self._text = bound, multiple, per_module, text
        self.holds_updates = multiple is not None

    def spec(self) -> str:
        return f"clip:{self._text}"

    def start(self, modules, template, *, similarity, weighting, similarity_keys, clients):
        kw = dict(similarity=similarity, weighting=weighting, similarity_keys=similarity_keys)
        if self.holds_updates:
            return ClipHeld(self, modules, template, clients=clients, **kw)
        return ClipStream(self, modules, template, **kw)


_HELP = "give a bound B > 0 or a multiple of the phase's median norm, e.g. clip:5, clip:median*2, clip:5:module"


def _number(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (v > 0 and math.isfinite(v)):
        raise AggregatorError(_HELP)
    return v


def _clip(arg: str | None) -> Aggregator:
    body, _, scope = (arg or "").partition(":")
    if scope not in ("", "module", "whole") or not body:
        raise AggregatorError(_HELP)
    if body.startswith("median"):
        mult = body[len("median"):]
        if mult and not mult.startswith("*"):
            raise AggregatorError(_HELP)
        return Clip(None, _number(mult[1:]) if mult else 1.0, scope == "module", arg)
    return Clip(_number(body), None, scope == "module", arg)


PLUGIN = AggregatorSpec("clip", "norm clipping in front of the mean: a fixed bound, or K x the phase's median norm",
                        _clip, arg_help="B or median*K, then :module to clip each module (default: the whole update)")
