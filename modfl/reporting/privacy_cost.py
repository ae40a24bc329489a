"""`modfl cost --dp ...`: the Gaussian releases a run with differential privacy will count, by planning its phases
without training (docs/architecture.md, "Differential privacy"). `modfl cost` turns them into epsilon with the run's
own accountant. Each phase that uploads counts `PrivacySpec.releases(uploads, similarity)`, the rule the loop counts
with, so for a strategy whose phase structure does not depend on training the figure is the run's. FedLAMA's syncs
follow its intervals, which adapt on the clients' spread; under central DP no spread is released (it sees zero)."""

from __future__ import annotations

from typing import Mapping

import torch

from modfl.core.plan import plan_phase
from modfl.core.privacy import PrivacySpec
from modfl.core.strategy import PhaseResult, StrategyContext


def planned_releases(strategy, ctx: StrategyContext, state: Mapping[str, torch.Tensor], spec: PrivacySpec) -> int:
    """The releases of a run of `strategy` (already `setup(ctx)`), walking its phases with made-up S_m."""
    similarity = {m: 1.0 - i / (len(ctx.modules) + 1) for i, m in enumerate(ctx.modules)}
    total = 0
    for r in range(ctx.rounds):
        phase = strategy.begin_round(r)
        while phase is not None:
            plan = plan_phase(ctx, phase, where=f"strategy {strategy.label()}, round {r}")
            total += spec.releases(bool(plan.upload), phase.similarity)
            zeros = {k: 0.0 for k in plan.upload}
            result = PhaseResult(round=r, phase=phase, participants=plan.clients,
                                 weights={c: 1.0 / len(plan.clients) for c in plan.clients},
                                 similarity={m: similarity[m] for m in plan.uploaded} if phase.similarity else {},
                                 update={k: torch.zeros(state[k].shape) for k in plan.upload},
                                 key_sq_norm_weighted=zeros, key_sq_norm_mean=dict(zeros))
            phase = strategy.end_phase(r, phase, result)
    return total
