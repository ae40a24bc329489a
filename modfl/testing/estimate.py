"""Comparing a strategy's announced communication cost with bytes actually counted."""

from __future__ import annotations

from modfl.core.strategy import CostEstimate
from modfl.testing.violation import Findings


def compare_estimate(est, actual: int, rounds: int, f: Findings, against: str) -> None:
    """Add a finding when `est` (a strategy's estimate_cost) disagrees with `actual` bytes; None is not checked."""
    if est is None:
        return
    if not isinstance(est, CostEstimate):
        f.add(f"estimate_cost() returned {type(est).__name__}; return a modfl.core.strategy.CostEstimate or None")
        return
    ints = all(isinstance(v, int) and not isinstance(v, bool) for v in (est.low, est.high))
    if not ints or est.low < 0 or est.high < est.low:
        f.add(f"estimate_cost() gives low={est.low!r}, high={est.high!r}; they must be ints with 0 <= low <= high")
        return
    if est.exact and est.low != est.high:
        f.add(f"estimate_cost() says exact but low {est.low} != high {est.high}")
    if est.exact and actual != est.low:
        f.add(f"estimate_cost() announces exactly {est.low} bytes ({est.formula}) for {rounds} rounds, but "
              f"{against} total {actual} (off by {actual - est.low:+d}); fix the formula or the phases")
    elif not est.exact and not est.low <= actual <= est.high:
        f.add(f"estimate_cost() bounds the cost to [{est.low}, {est.high}] bytes ({est.formula}) for {rounds} rounds, "
              f"but {against} total {actual}; widen the bounds or fix the phases")
