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
from modfl.core.strategy import StrategyContext
from modfl.reporting.codec_cost import dry_result


def planned_releases(strategy, ctx: StrategyContext, state: Mapping[str, torch.Tensor], spec: PrivacySpec) -> int:
    """The releases of a run of `strategy` (already `setup(ctx)`), walking its phases with made-up S_m."""
    similarity = {m: 1.0 - i / (len(ctx.modules) + 1) for i, m in enumerate(ctx.modules)}
    total = 0
    for r in range(ctx.rounds):
        phase = strategy.begin_round(r)
        while phase is not None:
            plan = plan_phase(ctx, phase, where=f"strategy {strategy.label()}, round {r}")
            total += spec.releases(bool(plan.upload), phase.similarity)
            phase = strategy.end_phase(r, phase, dry_result(r, phase, plan, state, similarity))
    return total
