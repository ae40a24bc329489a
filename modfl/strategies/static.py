"""static: the two-phase round with a fixed phase-2 module set M~ (the paper's m-methods: m1, m14, m35, m45, m235, ...).

`--modules 35` (or `m35`, `3,5`, or names `view,grasp_head`); indices are 1-based in the model's partition order.
"""

from __future__ import annotations

from typing import Mapping

from modfl.core.params import Param
from modfl.core.plugins import StrategySpec
from modfl.core.strategy import CostEstimate, StrategyContext, modules_bytes
from modfl.errors import ConfigError
from modfl.strategies.twophase import TwoPhase, two_phase_cost


class StaticModules(TwoPhase):
    def __init__(self, modules: str | None = None, tau1: int | None = None, tau2: int | None = None,
                 similarity_buffers: bool = False):
        super().__init__(tau1=tau1, tau2=tau2, similarity_buffers=similarity_buffers, modules=modules)
        if modules is None:
            raise ConfigError("strategy static needs --modules: 1-based indices or names from `modfl models MODEL` (e.g. --modules 35)")
        self.modules_spec = modules
        self.chosen: tuple[str, ...] = ()

    def setup(self, ctx: StrategyContext) -> None:
        super().setup(ctx)
        self.chosen = ctx.partition.resolve(self.modules_spec)

    def select(self, r: int, similarity: Mapping[str, float]) -> tuple[str, ...]:
        return self.chosen

    def label(self) -> str:
        return self.ctx.partition.notation(self.chosen) if self.ctx else f"m{self.modules_spec}"

    def estimate_cost(self, ctx: StrategyContext) -> CostEstimate:
        chosen = ctx.partition.resolve(self.modules_spec)
        c = two_phase_cost(ctx, modules_bytes(ctx, chosen))
        return CostEstimate(c, c, True, "2nR(|w|+|w[M~]|)+n|w|")


PLUGIN = StrategySpec(
    name="static",
    description="two-phase module-wise FL with a fixed phase-2 module set (the paper's m-methods, e.g. m35)",
    factory=StaticModules,
    params=(
        Param("modules", str, None, "phase-2 modules: indices (35, m35, 3,5) or names (view,grasp_head)", nullable=True),
        Param("tau1", int, None, "phase-1 local epochs (default: --local-epochs)", min=1, nullable=True),
        Param("tau2", int, None, "phase-2 local epochs (default: --local-epochs)", min=1, nullable=True),
        Param("similarity_buffers", bool, False, "let the logged S_m cover the floating-point buffers too"),
    ),
)
