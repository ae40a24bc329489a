"""`mean`: the sample-weighted streaming mean (the default; `modfl.core.aggregator.MEAN`, the UpdateAccumulator)."""

from __future__ import annotations

from modfl.core.aggregator import MEAN, Aggregator, AggregatorError
from modfl.core.plugins import AggregatorSpec


def _mean(arg: str | None) -> Aggregator:
    if arg is not None:
        raise AggregatorError("the mean takes no argument; write --aggregate mean")
    return MEAN


PLUGIN = AggregatorSpec("mean", "sample-weighted streaming mean (the default; O(|w|) memory)", _mean)
