"""One phase planner: the loop, `modfl cost` and the test kit agree on every built-in strategy's bytes, and a phase
that names what the model lacks is refused before anything is sent or trained."""

import pytest
import torch

from modfl.core import plugins
from modfl.core.plan import PhaseError, build_context, plan_phase
from modfl.core.strategy import Phase
from modfl.reporting.cost import estimate_methods
from modfl.testing.driver import StrategyDriver

from fedutil import toy_federation

METHODS = [("fedavg", {}, "t1"), ("iso", {}, "iso"), ("static", {"modules": "35"}, "m35"),
           ("adaptive", {"zeta": 2}, "a2"), ("fedlama", {"warmup_rounds": 0}, None)]


@pytest.mark.parametrize("name,params,label", METHODS)
def test_loop_cost_and_kit_agree_on_bytes(name, params, label):
    rounds, clients = 3, 4
    asm = toy_federation(name, clients=clients, rounds=rounds, extra=params)
    fed = asm.federation
    # every phase the loop will run is planned by plan_phase; record the plans' byte totals as the loop runs them
    planned = []
    orig = fed._run_phase

    def spy(r, pi, plan):
        planned.append(plan.bytes_total)
        return orig(r, pi, plan)

    fed._run_phase = spy
    fed.run()
    assert sum(planned) == fed.ledger.total()
    # the test kit drives a fresh instance through the same planner over the same partition and sample counts
    spec = plugins.load("strategies", name)
    drv = StrategyDriver(asm.partition, fed.global_state, num_clients=clients, rounds=rounds,
                         client_samples=dict(fed.ctx.client_samples), strict_sync=(name != "fedlama"),
                         param_keys=fed.param_keys)
    kit_strategy = spec.factory(**params)
    kit_strategy.setup(drv.ctx)
    drv.run(kit_strategy)
    est = spec.factory(**params)
    est.setup(fed.ctx)
    cost = est.estimate_cost(fed.ctx)
    if cost.exact:
        assert drv.total_bytes == fed.ledger.total() == cost.low
    else:
        assert cost.low <= fed.ledger.total() <= cost.high
        assert cost.low <= drv.total_bytes <= cost.high
    if label is not None:
        # `modfl cost` resolves the paper's label through the strategy's own spec and gives the same estimate
        row = estimate_methods("toy", None, clients, rounds, [label])[0]
        assert row["strategy"] == name
        if cost.exact:
            assert row["bytes_low"] == fed.ledger.total()


def test_plan_counts_download_broadcast_and_upload_per_participant():
    asm = toy_federation("fedavg", clients=3, rounds=1)
    ctx = asm.federation.ctx
    mods = ctx.modules
    plan = plan_phase(ctx, Phase("p", train=mods[:1], upload=mods[:1], download=mods, broadcast_after=mods[1:2],
                                 clients=(2, 0)))
    assert plan.clients == (0, 2)
    assert plan.bytes_down_each == ctx.model_bytes + ctx.module_bytes[mods[1]]
    assert plan.bytes_up_each == ctx.module_bytes[mods[0]]
    assert plan.bytes_total == 2 * (ctx.model_bytes + ctx.module_bytes[mods[1]] + ctx.module_bytes[mods[0]])
    assert plan.trained == plan.uploaded == mods[:1]


def test_unknown_module_key_or_client_is_a_phase_error_listing_every_problem():
    asm = toy_federation("fedavg", clients=2, rounds=1)
    ctx = asm.federation.ctx
    with pytest.raises(PhaseError) as e:
        plan_phase(ctx, Phase("p", train=("nope",), upload=("nope",), clients=(5,)), where="strategy x")
    assert "unknown module(s) in train: nope" in str(e.value) and "this model's modules are" in str(e.value)
    assert len(e.value.problems) == 3                     # train, upload, clients
    with pytest.raises(PhaseError, match="non-travelling"):
        plan_phase(ctx, Phase("p", train=(), upload=(), upload_keys=("missing.weight",)))


def test_the_loop_refuses_a_bad_phase_before_any_training():
    asm = toy_federation("fedavg", clients=2, rounds=1)
    fed = asm.federation
    fed.strategy.begin_round = lambda r: Phase("bad", train=("headz",), upload=("headz",))
    trained = []
    fed.transport.run_phase = lambda work: trained.append(work) or iter(())
    with pytest.raises(PhaseError, match="unknown module"):
        fed.run()
    assert trained == [] and fed.ledger.total() == 0


def test_build_context_is_the_one_context():
    asm = toy_federation("fedavg", clients=3, rounds=2)
    fed = asm.federation
    state = {k: v.clone() for k, v in fed.global_state.items()}
    ctx = build_context(asm.partition, state, 3, dict(fed.ctx.client_samples), 2, 1, 0)
    assert ctx == fed.ctx
    assert ctx.key_shapes and all(isinstance(s, tuple) for s in ctx.key_shapes.values())
    assert not any(not torch.is_floating_point(state[k]) for k in ctx.key_module)
