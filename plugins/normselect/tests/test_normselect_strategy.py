"""normselect: the selection math by hand, the modfl contract through modfl.testing, and a real short run."""

from __future__ import annotations

import math
from importlib import metadata

import pytest
import torch

from modfl.core.partition import ModulePartition
from modfl.core.plugins import load
from modfl.core.strategy import PhaseResult
from modfl.errors import ConfigError
from modfl.testing import (ContractViolation, check_cost_matches_ledger, check_state_roundtrip, check_strategy,
                           check_strategy_plugin, context_from_state, default_model)
from modfl_normselect import PLUGIN, NormSelect


def three_module_ctx():
    part = ModulePartition.from_prefixes([("a", "a."), ("b", "b."), ("c", "c.")])
    state = {"a.w": torch.zeros(4), "b.w": torch.zeros(1), "b.v": torch.zeros(3), "c.w": torch.zeros(16)}
    return context_from_state(part, state, num_clients=2, rounds=3)


def full_result(ctx, strategy, r, update):
    phase = strategy.begin_round(r)
    return phase, PhaseResult(round=r, phase=phase, participants=(0, 1), weights={0: 0.5, 1: 0.5},
                              similarity={m: 0.0 for m in ctx.modules}, update=update)


def test_rms_then_relative_scores_pick_the_expected_modules():
    ctx = three_module_ctx()
    s = NormSelect(zeta=1)
    s.setup(ctx)
    # round 0: no reference yet -> rms: a = 2/sqrt(4) = 1, b = sqrt(1+3)/sqrt(4) = 1, c = 8/sqrt(16) = 2
    upd0 = {"a.w": torch.full((4,), 1.0), "b.w": torch.tensor([1.0]), "b.v": torch.tensor([1.0, 1.0, 1.0]),
            "c.w": torch.full((16,), 2.0)}
    phase, res = full_result(ctx, s, 0, upd0)
    nxt = s.end_phase(0, phase, res)
    assert nxt.train == nxt.upload == nxt.broadcast_after == ("c",) and nxt.download == ctx.modules
    assert s.history[-1]["score"] == pytest.approx({"a": 1.0, "b": 1.0, "c": 2.0})
    assert s.reference == pytest.approx({"a": 2.0, "b": 2.0, "c": 8.0})
    assert s.end_phase(0, nxt, res) is None
    # round 1: relative to round 0: a keeps 3/4 of its movement, b 1/2, c 1/8 -> a
    upd1 = {"a.w": torch.full((4,), 0.75), "b.w": torch.tensor([0.5]), "b.v": torch.tensor([0.5, 0.5, 0.5]),
            "c.w": torch.full((16,), 0.25)}
    phase, res = full_result(ctx, s, 1, upd1)
    assert s.end_phase(1, phase, res).train == ("a",)
    assert s.history[-1]["score"] == pytest.approx({"a": 0.75, "b": 0.5, "c": 0.125})
    # a tie goes to the earlier module; zeta=2 keeps partition order
    s2 = NormSelect(zeta=2, score="rms")
    s2.setup(ctx)
    phase, res = full_result(ctx, s2, 0, {"a.w": torch.ones(4), "b.w": torch.ones(1), "b.v": torch.ones(3),
                                         "c.w": torch.zeros(16)})
    assert s2.end_phase(0, phase, res).train == ("a", "b")


def test_zero_reference_scores_zero():
    ctx = three_module_ctx()
    s = NormSelect(zeta=1)
    s.setup(ctx)
    zero_c = {"a.w": torch.ones(4), "b.w": torch.ones(1), "b.v": torch.ones(3), "c.w": torch.zeros(16)}
    phase, res = full_result(ctx, s, 0, zero_c)
    s.end_phase(0, phase, res)
    phase, res = full_result(ctx, s, 1, {k: v + 1 for k, v in zero_c.items()})
    s.end_phase(1, phase, res)
    assert s.history[-1]["score"]["c"] == 0.0 and math.isfinite(s.history[-1]["score"]["a"])


def test_bad_parameters_are_one_line_errors():
    with pytest.raises(ConfigError, match="--score must be one of relative, rms; got 'l1'"):
        NormSelect(score="l1")
    s = NormSelect(zeta=9)
    with pytest.raises(ConfigError, match=r"--zeta 9 is out of range: this model has 3 modules"):
        s.setup(three_module_ctx())


@pytest.mark.parametrize("params", [{"zeta": 2}, {"zeta": 1, "score": "rms"}, {"zeta": 3, "tau2": 2}])
def test_passes_the_modfl_strategy_contract(params):
    check_strategy_plugin(PLUGIN, params)


class ForgetsReference(NormSelect):
    def state_dict(self):
        return {"history": self.history}


def test_the_reference_must_be_state_to_resume():
    check_state_roundtrip(lambda: NormSelect(zeta=2))
    with pytest.raises(ContractViolation, match="differs from the uninterrupted run"):
        check_state_roundtrip(lambda: ForgetsReference(zeta=2))


def test_cost_bounds_hold_on_synthetic_and_real_runs():
    records = check_strategy(lambda: NormSelect(zeta=2))
    assert [r.phase.name for r in records[:2]] == ["full", "partial"]
    from modfl.models.toy_task import ToyTask
    torch.manual_seed(0)
    model = default_model()
    ledger = check_cost_matches_ledger(lambda: NormSelect(zeta=2), model, ToyTask(3, 0, samples_per_client=16))
    assert ledger.total() > 0


def test_installed_and_registered():
    dist = metadata.distribution("modfl-normselect")
    eps = [ep for ep in dist.entry_points if ep.group == "modfl.strategies"]
    assert [(ep.name, ep.value) for ep in eps] == [("normselect", "modfl_normselect:PLUGIN")]
    assert load("strategies", "normselect") is PLUGIN
