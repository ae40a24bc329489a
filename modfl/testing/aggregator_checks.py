"""Aggregator plugins: the contract every aggregation rule must keep for the loop's accounting to hold
(docs/plugins.md, "Aggregators")."""

from __future__ import annotations

import math
from typing import Any, Sequence

import torch

from modfl.core.accumulator import AggregateResult, UpdateRejected
from modfl.core.aggregator import Aggregator
from modfl.core.plugins import AggregatorSpec
from modfl.testing.violation import Findings

#: a small phase: two modules, one with a buffer that S_m does not count, one tensor large enough for the blocked norms
TEMPLATE = {"a.w": torch.zeros(40, 2048), "a.b": torch.zeros(7), "a.bn": torch.zeros(5), "b.w": torch.zeros(3, 4)}
MODULES = {"a": ["a.w", "a.b", "a.bn"], "b": ["b.w"]}
SIM_KEYS = ("a.w", "a.b", "b.w")


def _updates(n: int, seed: int) -> list[dict[str, torch.Tensor]]:
    g = torch.Generator().manual_seed(seed)
    return [{k: torch.randn(v.shape, generator=g) for k, v in TEMPLATE.items()} for _ in range(n)]


def _run(agg: Aggregator, updates: Sequence[dict], samples: Sequence[int], weighting: str = "samples"
         ) -> AggregateResult:
    a = agg.start(MODULES, TEMPLATE, similarity=True, weighting=weighting, similarity_keys=SIM_KEYS,
                  clients=len(updates))
    for cid, (u, s) in enumerate(zip(updates, samples)):
        a.add(cid, s, u)
    return a.finalize()


def _check_result(res: AggregateResult, n: int, f: Findings) -> None:
    if set(res.update) != set(TEMPLATE):
        f.add(f"finalize() must give exactly the phase's keys, got {sorted(res.update)}")
        return
    for k, t in res.update.items():
        if tuple(t.shape) != tuple(TEMPLATE[k].shape) or t.dtype != TEMPLATE[k].dtype or not bool(
                torch.isfinite(t).all()):
            f.add(f"the update of {k} must be finite, with the template's shape and dtype")
    if res.participants != tuple(range(n)):
        f.add(f"participants must be every client added, in id order; got {res.participants}")
    w = list(res.weights.values())
    if set(res.weights) != set(range(n)) or min(w) < 0 or abs(sum(w) - 1) > 1e-9:
        f.add("weights must give every participant a share >= 0, summing to 1")
    if set(res.similarity) != set(MODULES) or any(s is not None and not -1 - 1e-9 <= s <= 1 + 1e-9
                                                   for s in res.similarity.values()):
        f.add("similarity must give S_m in [-1, 1] (or None) for every module")
    if set(res.key_sq_norm_weighted) != set(TEMPLATE) or any(not math.isfinite(v) or v < 0
                                                             for v in res.key_sq_norm_weighted.values()):
        f.add("key_sq_norm_weighted must hold a finite, non-negative moment for every key (FedLAMA reads it)")


def check_aggregator(agg: Any, n: int | None = None) -> None:
    """A built rule. Finds: not a `modfl.core.aggregator.Aggregator`; an empty `spec()`; a result that is not the
    phase's keys, shapes and dtypes, or whose participants, weights, S_m or moments are malformed; identical updates
    (of norm ~0.03, within any sensible clipping bound) that do not come back as that update; two runs over the same
    updates that differ (a run must be bitwise reproducible); a NaN update, or an update out of client-id order, that
    is not refused."""
    f = Findings(f"aggregator {getattr(agg, 'name', agg)!r}")
    if not isinstance(agg, Aggregator):
        f.add(f"an aggregator factory must return a modfl.core.aggregator.Aggregator, not {type(agg).__name__}")
        f.raise_if_any()
    if not isinstance(agg.spec(), str) or not agg.spec():
        f.add("spec() must return the text that names this rule (e.g. 'trimmed:0.1')")
    n = n or max(5, agg.min_clients())
    ups, samples = _updates(n, 3), [3 + 2 * i for i in range(n)]
    res = _run(agg, ups, samples)
    _check_result(res, n, f)
    again = _run(agg, ups, samples)
    if any(not torch.equal(res.update[k], again.update[k]) for k in res.update):
        f.add("two aggregations of the same updates differ; a run must be bitwise reproducible")
    small = {k: v * 1e-4 for k, v in ups[0].items()}      # norm ~0.03: within any sensible clipping bound
    same = _run(agg, [small] * n, samples)
    if any(not torch.allclose(same.update[k], small[k], rtol=1e-5, atol=1e-10) for k in TEMPLATE):
        f.add("n identical updates (of norm ~0.03) must aggregate to that update")
    _check_refusals(agg, n, f)
    f.raise_if_any()


def _check_refusals(agg: Aggregator, n: int, f: Findings) -> None:
    bad = _updates(n, 4)
    bad[1]["b.w"][0, 0] = float("nan")
    try:
        _run(agg, bad, [1] * n)
        f.add("an update holding NaN must be refused (UpdateRejected) before the rule sees it")
    except UpdateRejected:
        pass
    a = agg.start(MODULES, TEMPLATE, similarity=True, weighting="samples", similarity_keys=SIM_KEYS, clients=n)
    a.add(1, 1, bad[0])
    try:
        a.add(0, 1, bad[2])
        f.add("an update out of client-id order must be refused (RuntimeError): the order makes runs bitwise")
    except RuntimeError:
        pass


def check_aggregator_plugin(spec: AggregatorSpec, args: Sequence[str | None] = (None,)) -> None:
    """The spec and the rule each `arg` builds (e.g. `("0.1", "0.2")` for trimmed)."""
    from modfl.testing.spec_checks import check_spec
    check_spec(spec)
    for arg in args:
        check_aggregator(spec.factory(arg))
