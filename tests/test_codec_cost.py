"""`modfl cost --codec`: the bytes a run with codecs bills, predicted by planning its phases (docs/architecture.md,
"Codecs")."""

from __future__ import annotations

import pytest

from fedutil import toy_federation
from modfl.core import plugins
from modfl.core.codec import Codecs
from modfl.reporting.codec_cost import simulate_bytes
from modfl.reporting.cost import context_for, estimate_methods, method_strategy

LABELS = {"fedavg": "t1", "static": "m45", "adaptive": "a1", "fedlama": "fedlama", "iso": "iso"}
EXTRA = {"fedavg": {}, "static": {"modules": "45"}, "adaptive": {"zeta": 1}, "fedlama": {}, "iso": {}}


@pytest.mark.parametrize("label", ["t1", "t2", "m45", "fedlama", "iso"])
def test_the_simulation_without_codecs_is_the_strategies_own_formula(label):
    ctx, state = context_for("toy", None, 5, 4, with_state=True)
    name, params = method_strategy(label)
    spec = plugins.load("strategies", name)
    strat = spec.factory(**params)
    strat.setup(ctx)
    est = strat.estimate_cost(ctx)
    strat = spec.factory(**params)
    strat.setup(ctx)
    assert est.exact and simulate_bytes(strat, ctx, state, Codecs()) == est.low


@pytest.mark.parametrize("strategy", list(LABELS))
@pytest.mark.parametrize("codec,down", [("int8", "int8"), ("topk:0.05", "int8:stochastic"), ("fp16", "none")])
def test_cost_equals_the_ledger_for_fixed_size_codecs(strategy, codec, down):
    rows = estimate_methods("toy", None, 4, 3, [LABELS[strategy]], codec={"up": codec, "down": down})
    fed = toy_federation(strategy, rounds=3, extra=EXTRA[strategy], codec=codec, down_codec=down).federation
    fed.run()
    row = rows[0]
    if row["exact"]:
        assert row["bytes_low"] == fed.ledger.total()
    else:
        assert row["bytes_low"] <= fed.ledger.total() <= row["bytes_high"]
    assert row["exact"] == (strategy != "adaptive")


def test_policy_is_predicted_too():
    rows = estimate_methods("toy", None, 4, 3, ["m45"], codec={"policy": "focus:fp16/int8", "down": "int8"})
    fed = toy_federation("static", rounds=3, extra=EXTRA["static"], codec_policy="focus:fp16/int8",
                         down_codec="int8").federation
    fed.run()
    assert rows[0]["exact"] and rows[0]["bytes_low"] == fed.ledger.total()
