"""static: the two-phase round with a fixed phase-2 module set M~ (the paper's m-methods: m1, m14, m35, m45, m235, ...).

`--modules 35` (or `m35`, `3,5`, or names `view,grasp_head`); indices are 1-based in the model's partition order.
"""

from __future__ import annotations

import re
from typing import Mapping

from modfl.core.params import Knob
from modfl.core.plugins import StrategySpec
from modfl.core.strategy import CostEstimate, StrategyContext, modules_bytes
from modfl.errors import ConfigError
from modfl.strategies.twophase import TwoPhase, two_phase_cost


class StaticModules(TwoPhase):
    modules = Knob(str, None, "phase-2 modules: indices (35, m35, 3,5) or names (view,grasp_head)")

    def __init__(self, **params):
        super().__init__(**params)
        if self.modules is None:
            raise ConfigError("strategy static needs --modules: 1-based indices or names from `modfl models MODEL` "
                              "(e.g. --modules 35)")
        self.chosen: tuple[str, ...] = ()

    def setup(self, ctx: StrategyContext) -> None:
        super().setup(ctx)
        self.chosen = ctx.partition.resolve(self.modules)

    def select(self, r: int, similarity: Mapping[str, float]) -> tuple[str, ...]:
        return self.chosen

    def label(self) -> str:
        return self.ctx.partition.notation(self.chosen) if self.ctx else f"m{self.modules}"

    def estimate_cost(self, ctx: StrategyContext) -> CostEstimate:
        chosen = ctx.partition.resolve(self.modules)
        m = self.cohort_size(ctx)
        c = two_phase_cost(ctx, modules_bytes(ctx, chosen), m)
        return CostEstimate(c, c, True, "Rm(3|w|+|w[M~]|)" if m < ctx.num_clients else "2nR(|w|+|w[M~]|)+n|w|")


def parse_label(label: str) -> dict | None:
    """m<digits> (the paper's m35, m235, ...): the 1-based module indices of phase 2."""
    m = re.fullmatch(r"m(\d+)", label)
    return {"modules": m.group(1)} if m else None


PLUGIN = StrategySpec(
    name="static",
    description="two-phase module-wise FL with a fixed phase-2 module set (the paper's m-methods, e.g. m35)",
    factory=StaticModules,
    parse_label=parse_label,
    labels=("m1", "m14", "m35", "m45", "m135", "m235", "m245", "m2345"),   # the paper's Table I
    rank=40,
)
