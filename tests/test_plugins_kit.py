"""modfl.testing catches real plugin mistakes, with messages that name the problem - and passes the built-ins."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from modfl.core import plugins
from modfl.core.partition import ModulePartition
from modfl.core.strategy import CostEstimate, Phase, Strategy
from modfl.models.toy import ToyNet
from modfl.models.toy_task import ToyTask
from modfl.strategies.adaptive import Adaptive
from modfl.strategies.fedavg import FedAvg
from modfl.strategies.static import StaticModules
from modfl.strategies.twophase import TwoPhase
from modfl.testing import (ContractViolation, check_cost_matches_ledger, check_frozen_modules_unchanged, check_model,
                           check_partition, check_spec, check_state_roundtrip, check_strategy, check_task,
                           check_task_reproducible)


@pytest.fixture(autouse=True)
def _builtins_only(monkeypatch):
    monkeypatch.setenv("MODFL_DISABLE_PLUGIN_AUTOLOAD", "1")


def small_task(n=2, seed=0):
    return ToyTask(n, seed, samples_per_client=16, test_samples=64)


def model():
    torch.manual_seed(0)
    return ToyNet(hidden=16)


# -- the built-ins pass (no false alarms) ----------------------------------------------------------------------------
@pytest.mark.parametrize("make", [lambda: FedAvg(), lambda: Adaptive(zeta=2), lambda: StaticModules(modules="35"),
                                  lambda: plugins.load("strategies", "iso").factory()])
def test_builtin_strategies_pass(make):
    records = check_strategy(make)
    assert records and all(r.phase.name for r in records)
    check_state_roundtrip(make, rounds=4)


def test_builtin_model_and_task_pass():
    m, t = model(), small_task()
    check_model(m, t)
    check_task(t, m)
    check_frozen_modules_unchanged(m, t)
    check_task_reproducible(ToyTask, num_clients=2, seed=3, samples_per_client=8)
    for name in ("fedavg", "adaptive", "static"):
        check_spec(plugins.load("strategies", name))
    check_spec(plugins.load("models", "toy"))


# -- partitions ----------------------------------------------------------------------------------------------------------
class ForgotAModule(ToyNet):
    def partition(self):
        return ModulePartition.from_prefixes([(n, n + ".") for n in ("encoder", "context", "fusion", "cls_head")])


class OverlappingPrefixes(ToyNet):
    def partition(self):
        # "cls" has no trailing dot: it claims cls_head.* which cls_head. also claims
        return ModulePartition.from_prefixes([("encoder", "encoder."), ("context", "context."), ("fusion", "fusion."),
                                              ("cls", "cls"), ("cls_head", "cls_head."), ("reg_head", "reg_head.")])


def test_partition_missing_keys_are_named():
    with pytest.raises(ContractViolation) as e:
        check_partition(ForgotAModule(hidden=8))
    msg = str(e.value)
    assert "belong to no module" in msg and "reg_head.weight" in msg and "reg_head.bias" in msg


def test_partition_double_claims_are_named():
    with pytest.raises(ContractViolation) as e:
        check_partition(OverlappingPrefixes(hidden=8))
    msg = str(e.value)
    assert "claimed by several modules" in msg and "cls_head.weight (cls and cls_head)" in msg
    assert "end prefixes with '.'" in msg


def test_partition_module_without_travelling_tensors():
    m = ToyNet(hidden=8)
    part = ModulePartition.from_prefixes([("encoder", ("encoder.0.", "encoder.1.weight", "encoder.1.bias",
                                                       "encoder.1.running_")), ("counter", "encoder.1.num_batches"),
                                          ("rest", ("context.", "fusion.", "cls_head.", "reg_head."))])
    with pytest.raises(ContractViolation, match="module 'counter' owns only integer tensors"):
        check_partition(partition=part, state=m.state_dict())


# -- models that mutate what they must not ---------------------------------------------------------------------------
class RetrainsEverything(ToyNet):
    """Calls self.train() inside the loss: BatchNorm layers of frozen modules collect statistics again."""

    def training_loss(self, batch):
        self.train()
        return super().training_loss(batch)


class EditsFrozenWeights(ToyNet):
    """Nudges the context weights in place during the forward pass (a hand-rolled 'weight decay')."""

    def forward(self, x):
        with torch.no_grad():
            self.context[0].weight.mul_(0.999)
        return super().forward(x)


def test_frozen_module_mutation_by_train_mode_is_reported():
    with pytest.raises(ContractViolation) as e:
        check_frozen_modules_unchanged(RetrainsEverything(hidden=8), small_task())
    msg = str(e.value)
    assert "training only 'cls_head' changed frozen module(s) encoder, context" in msg
    assert "running_mean" in msg and "do not call .train()" in msg


def test_frozen_module_mutation_by_inplace_edit_is_reported():
    with pytest.raises(ContractViolation) as e:
        check_frozen_modules_unchanged(EditsFrozenWeights(hidden=8), small_task(), modules=("encoder", "reg_head"))
    msg = str(e.value)
    assert "training only 'encoder' changed frozen module(s) context: context.0.weight" in msg
    assert "training only 'reg_head' changed frozen module(s) context" in msg


class DeadHead(ToyNet):
    def training_loss(self, batch):
        logits, reg = self(batch["x"])
        ce = torch.nn.functional.cross_entropy(logits, batch["y"])
        return ce + 0.0 * reg.detach().sum(), {"ce": float(ce.detach())}


class FixedEncoder(ToyNet):
    def __init__(self, **kw):
        super().__init__(**kw)
        self.encoder[0].weight.requires_grad_(False)


class BadLossType(ToyNet):
    def training_loss(self, batch):
        loss, m = super().training_loss(batch)
        return float(loss.detach()), m


def test_model_contract_mistakes_are_reported():
    with pytest.raises(ContractViolation, match="module 'reg_head' gets no gradient from training_loss"):
        check_model(DeadHead(hidden=8), small_task())
    with pytest.raises(ContractViolation, match=r"encoder\.0\.weight have requires_grad=False.*register_buffer"):
        check_model(FixedEncoder(hidden=8), small_task())
    with pytest.raises(ContractViolation, match="must be a floating-point scalar tensor"):
        check_model(BadLossType(hidden=8), small_task())


# -- tasks ---------------------------------------------------------------------------------------------------------------
class DriftingEval(ToyTask):
    """Draws evaluation noise from a generator created once, so each call sees other noise."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.rng = np.random.default_rng(0)

    def evaluate(self, model, split):
        out = super().evaluate(model, split)
        out["accuracy"] += float(self.rng.normal(0, 0.01))
        return out


class GlobalNumpyData(ToyTask):
    def __init__(self, num_clients, seed, **kw):
        super().__init__(num_clients, seed, **kw)
        shift = torch.from_numpy(np.random.normal(size=(1, 16)).astype(np.float32))
        for c in range(num_clients):
            self._clients[c] = [dict(s, x=s["x"] + shift[0]) for s in self._clients[c]]


def test_task_mistakes_are_reported():
    with pytest.raises(ContractViolation, match="different results on two calls with the same seed"):
        check_task(DriftingEval(2, 0, samples_per_client=8, test_samples=32), model())
    with pytest.raises(ContractViolation, match="samples differ between two builds with seed 0"):
        check_task_reproducible(GlobalNumpyData, num_clients=2, seed=0, samples_per_client=8, test_samples=16)


# -- inconsistent strategies ---------------------------------------------------------------------------------------------
class NoRedownload(TwoPhase):
    """Phase 2 forgets to send w^{r+1/2} down: clients train on their own phase-1 models."""

    def select(self, r, similarity):
        return self.ctx.modules[-2:]

    def end_phase(self, r, phase, result):
        nxt = super().end_phase(r, phase, result)
        return None if nxt is None else Phase("partial", train=nxt.train, upload=nxt.upload, download=(),
                                              broadcast_after=nxt.broadcast_after)


class UploadsFrozen(FedAvg):
    def begin_round(self, r):
        p = super().begin_round(r)
        return Phase("full", train=self.ctx.modules[:2], upload=p.upload, download=p.download,
                     broadcast_after=p.broadcast_after)


class StringModules(FedAvg):
    def begin_round(self, r):
        return Phase("full", train="encoder", upload=("encoder",), download=("encoder",))


class NeverEnds(FedAvg):
    def end_phase(self, r, phase, result):
        return phase


class Typo(FedAvg):
    def begin_round(self, r):
        return Phase("full", train=("encoder", "fuson"), upload=("encoder",), download=self.ctx.modules)


def test_inconsistent_phases_are_reported():
    with pytest.raises(ContractViolation) as e:
        check_strategy(lambda: NoRedownload())
    msg = str(e.value)
    assert "round 0 phase 'partial'" in msg and "upload updates of module(s) cls_head, reg_head computed from copies" in msg
    assert "send them down first" in msg and "later phases with stale uploads are not listed" in msg
    with pytest.raises(ContractViolation, match=r"uploads module\(s\) it does not train: fusion, cls_head, reg_head"):
        check_strategy(lambda: UploadsFrozen())
    with pytest.raises(ContractViolation, match=r"train='encoder', a string; give a tuple of module names"):
        check_strategy(lambda: StringModules())
    with pytest.raises(ContractViolation, match="round 0 did not end after 8 phases"):
        check_strategy(lambda: NeverEnds())
    with pytest.raises(ContractViolation, match=r"unknown module\(s\) in train: fuson"):
        check_strategy(lambda: Typo())


class ForgetsInitialDownload(FedAvg):
    """Relies on clients already holding w^0 - true in memory, false for a robot that never got the model."""

    def begin_round(self, r):
        p = super().begin_round(r)
        return Phase("full", train=p.train, upload=p.upload, download=(), similarity=True,
                     broadcast_after=p.broadcast_after)

    def estimate_cost(self, ctx):
        c = 2 * ctx.num_clients * ctx.model_bytes * ctx.rounds
        return CostEstimate(c, c, True, "2nR|w|")


def test_missing_initial_download_is_reported_but_strict_sync_can_be_relaxed():
    with pytest.raises(ContractViolation, match="never received"):
        check_strategy(lambda: ForgetsInitialDownload())
    check_strategy(lambda: ForgetsInitialDownload(), strict_sync=False)   # its cost formula matches its phases


class WrongFormula(FedAvg):
    def estimate_cost(self, ctx):
        c = 2 * ctx.num_clients * ctx.model_bytes * ctx.rounds      # forgot the initial n|w|
        return CostEstimate(c, c, True, "2nR|w|")


def test_wrong_cost_estimate_is_reported_by_driver_and_by_a_real_run():
    with pytest.raises(ContractViolation, match=r"announces exactly \d+ bytes \(2nR\|w\|\).*off by \+"):
        check_strategy(lambda: WrongFormula())
    with pytest.raises(ContractViolation, match=r"the ledger of a real 2-round run on 2 clients total"):
        check_cost_matches_ledger(lambda: WrongFormula(), model(), small_task())
    ledger = check_cost_matches_ledger(lambda: Adaptive(zeta=2), model(), small_task())
    assert ledger.total() > 0


class RunningSum(Strategy):
    """Phase 2 trains the module with the largest S_m summed over all rounds so far."""

    keep_state = True

    def __init__(self):
        super().__init__()
        self.total: dict[str, float] = {}

    def begin_round(self, r):
        m = self.ctx.modules
        return Phase("full", train=m, upload=m, download=m if r == 0 else (), similarity=True)

    def end_phase(self, r, phase, result):
        if phase.name != "full":
            return None
        for k, v in result.similarity.items():
            self.total[k] = self.total.get(k, 0.0) + v
        best = max(self.ctx.modules, key=lambda k: (self.total[k], -self.ctx.modules.index(k)))
        return Phase("partial", train=(best,), upload=(best,), download=self.ctx.modules, broadcast_after=(best,))

    def state_dict(self):
        return {"total": self.total} if self.keep_state else {}

    def load_state_dict(self, state):
        self.total = dict(state.get("total", {}))


class ForgetfulRunningSum(RunningSum):
    keep_state = False


class CoinFlip(RunningSum):
    def end_phase(self, r, phase, result):
        if phase.name != "full":
            return None
        m = random.choice(self.ctx.modules)
        return Phase("partial", train=(m,), upload=(m,), download=self.ctx.modules, broadcast_after=(m,))


class TensorState(RunningSum):
    def state_dict(self):
        return {"total": torch.tensor(list(self.total.values()))}


def test_state_roundtrip_catches_forgotten_state_and_passes_kept_state():
    check_state_roundtrip(lambda: RunningSum(), rounds=5)
    with pytest.raises(ContractViolation) as e:
        check_state_roundtrip(lambda: ForgetfulRunningSum(), rounds=5)
    msg = str(e.value)
    assert "resumed after round" in msg and "differs from the uninterrupted run" in msg and "train:" in msg


def test_nondeterminism_and_unserialisable_state_are_reported():
    random.seed(1)
    with pytest.raises(ContractViolation, match="two runs on identical inputs made different decisions"):
        check_strategy(lambda: CoinFlip(), rounds=6)
    with pytest.raises(ContractViolation, match="not JSON-serialisable"):
        check_strategy(lambda: TensorState())


def test_spec_mistakes_are_reported():
    from modfl.core.params import Param
    from modfl.core.plugins import ModelSpec, StrategySpec
    bad = StrategySpec(name="My Strategy", description="", factory=FedAvg,
                       params=(Param("rounds", int, 1, "clashes"), Param("zeta", int, 0, "bad default", min=1)))
    with pytest.raises(ContractViolation) as e:
        check_spec(bad)
    msg = str(e.value)
    assert "short lowercase word" in msg and "description is empty" in msg
    assert "clashes with the run option --rounds" in msg and "default of parameter 'zeta' fails" in msg
    with pytest.raises(ContractViolation, match="default_preset 'paper' is not one of presets"):
        check_spec(ModelSpec(name="m", description="d", factory=ToyNet, task="toy", presets=("tiny",),
                             default_preset="paper"))
    with pytest.raises(ContractViolation, match="must resolve to one of StrategySpec"):
        check_spec(FedAvg)
