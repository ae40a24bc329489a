"""normselect: the paper's two-phase round, with phase 2 on the zeta modules whose aggregate update is still largest.

Where `adaptive` ranks modules by how much clients agree (S_m), normselect ranks them by how far each module still moves
on aggregate after phase 1. Both pick "slow-converging" modules; norms are cheaper (no unit-vector sum on the server)
and see a module that keeps moving even when clients disagree on where.

Scores, from G_m^r = sum_c k_c dw_{c,m} of round r's full phase:
  rms       s_m = ||G_m^r|| / sqrt(P_m)              update size per parameter (P_m = travelling elements of m)
  relative  s_m = ||G_m^r|| / ||G_m^{r0}||           how much of its first-round movement module m keeps; r0 is the
                                                     first round the strategy saw. Round r0 itself has no reference
                                                     yet and ranks by rms. A module with ||G_m^{r0}|| = 0 scores 0.
M~^r = the zeta modules with the highest s_m; ties go to the earlier module, the result is in partition order.
The reference norms are part of the state (resume must not re-anchor them), next to TwoPhase's per-round history.
Cost as for any two-phase method: 2nR(|w| + |w[M~]|) + n|w|, bounded by the smallest and largest zeta-module subsets.
"""

from __future__ import annotations

import math
from typing import Mapping

import torch

from modfl.core.params import Knob
from modfl.core.plugins import StrategySpec
from modfl.core.strategy import CostEstimate, Phase, PhaseResult, StrategyContext
from modfl.errors import ConfigError
from modfl.strategies.twophase import TwoPhase, zeta_cost_bounds

SCORES = ("relative", "rms")


def module_update_norms(update: Mapping[str, torch.Tensor], key_module: Mapping[str, str],
                        modules: tuple[str, ...]) -> tuple[dict[str, float], dict[str, int]]:
    """Per module: the L2 norm of the aggregated update over its keys, and its number of elements."""
    sq = dict.fromkeys(modules, 0.0)
    count = dict.fromkeys(modules, 0)
    for k, t in update.items():
        m = key_module[k]
        sq[m] += float(torch.linalg.vector_norm(t, dtype=torch.float64)) ** 2
        count[m] += t.numel()
    return {m: math.sqrt(v) for m, v in sq.items()}, count


def top_by_score(scores: Mapping[str, float], order: tuple[str, ...], zeta: int) -> tuple[str, ...]:
    ranked = sorted(order, key=lambda m: (-scores[m], order.index(m)))
    chosen = set(ranked[:zeta])
    return tuple(m for m in order if m in chosen)


class NormSelect(TwoPhase):
    # parameters are declared once, as knobs: they become --zeta/--score flags and config keys, and are validated
    # before __init__ runs (tau1/tau2 come from TwoPhase)
    zeta = Knob(int, 2, "number of modules trained in phase 2", min=1)
    score = Knob(str, "relative", "module score: relative (to the first round's norm) or rms (per parameter)",
                 choices=SCORES)

    def __init__(self, **params):
        super().__init__(**params)
        self.reference: dict[str, float] = {}       # ||G_m^{r0}||, fixed once set
        self._scores: dict[str, float] = {}

    def setup(self, ctx: StrategyContext) -> None:
        super().setup(ctx)
        n = len(ctx.modules)
        if not 1 <= self.zeta <= n:
            raise ConfigError(f"--zeta {self.zeta} is out of range: this model has {n} modules, so zeta must be in 1..{n}")

    def scores(self, norms: Mapping[str, float], counts: Mapping[str, int]) -> dict[str, float]:
        if self.score == "rms" or not self.reference:
            return {m: norms[m] / math.sqrt(counts[m]) if counts[m] else 0.0 for m in norms}
        return {m: norms[m] / self.reference[m] if self.reference.get(m, 0.0) > 0 else 0.0 for m in norms}

    def end_phase(self, r: int, phase: Phase, result: PhaseResult) -> Phase | None:
        norms = None
        if phase.name == "full":
            norms, counts = module_update_norms(result.update, self.ctx.key_module, self.ctx.modules)
            self._scores = self.scores(norms, counts)
            if not self.reference:
                self.reference = dict(norms)
        nxt = super().end_phase(r, phase, result)
        if norms is not None:
            self.history[-1].update(update_norm=norms, score=dict(self._scores))
        return nxt

    def select(self, r: int, similarity: Mapping[str, float]) -> tuple[str, ...]:
        return top_by_score(self._scores, self.ctx.modules, self.zeta)

    def state_dict(self) -> dict:
        return {**super().state_dict(), "reference": dict(self.reference)}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.reference = {k: float(v) for k, v in state.get("reference", {}).items()}

    def label(self) -> str:
        return f"n{self.zeta}" + ("" if self.score == "relative" else "-rms")

    def estimate_cost(self, ctx: StrategyContext) -> CostEstimate:
        return zeta_cost_bounds(ctx, self.zeta)


PLUGIN = StrategySpec(
    name="normselect",
    description="two-phase module-wise FL, phase 2 on the top-zeta modules by aggregate update norm (example plugin)",
    factory=NormSelect,
)
