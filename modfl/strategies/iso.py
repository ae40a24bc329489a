"""iso: isolated training. Every client trains its own model on its own data; nothing is sent.

Evaluation covers the clients' models (mean and spread). Communication cost is 0 by definition.
"""

from __future__ import annotations

from modfl.core.params import Knob
from modfl.core.plugins import StrategySpec
from modfl.core.strategy import CostEstimate, Phase, PhaseResult, Strategy, StrategyContext


class Isolated(Strategy):
    evaluates_clients = True
    tau = Knob(int, None, "local epochs per round (default: --local-epochs)", min=1)

    def setup(self, ctx: StrategyContext) -> None:
        super().setup(ctx)
        if self.tau is None:
            self.tau = ctx.local_epochs

    def begin_round(self, r: int) -> Phase:
        return Phase("local", train=self.ctx.modules, upload=(), download=(), local_epochs=self.tau, apply=False)

    def end_phase(self, r: int, phase: Phase, result: PhaseResult) -> Phase | None:
        return None

    def label(self) -> str:
        return "iso"

    def estimate_cost(self, ctx: StrategyContext) -> CostEstimate:
        return CostEstimate(0, 0, True, "0 (nothing is sent)")


PLUGIN = StrategySpec(
    name="iso",
    description="isolated training: each client alone, no communication (the paper's iso)",
    factory=Isolated,
    parse_label=lambda label: {} if label == "iso" else None,
    labels=("iso",),
    rank=10,
)
