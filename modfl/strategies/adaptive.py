"""adaptive: the paper's method. Each round, phase 2 trains the zeta modules with the highest S_m^r from phase 1.

Ties are broken by module order (the earlier module wins), so the selection is deterministic. `a2`, `a3` = zeta 2, 3.
S_m is taken over the trainable parameters (`--similarity-buffers` adds the floating-point buffers); a module whose
S_m is undefined (None: its aggregate update is zero, it did not move) ranks after every module with a defined S_m,
negative ones included (docs/architecture.md, "The math").
The cost cannot be known exactly in advance (M~ changes per round); `estimate_cost` bounds it by the smallest and the
largest zeta-subset.
"""

from __future__ import annotations

import math
import re
from typing import Mapping

from modfl.core.params import Knob
from modfl.core.plugins import StrategySpec
from modfl.core.strategy import CostEstimate, StrategyContext
from modfl.errors import ConfigError
from modfl.strategies.twophase import TwoPhase, zeta_cost_bounds


def top_zeta(similarity: Mapping[str, float | None], order: tuple[str, ...], zeta: int) -> tuple[str, ...]:
    """The zeta modules with the highest similarity; ties go to the earlier module; result in partition order.

    An undefined S_m (None, or NaN from a third-party source) ranks after every defined value: a module that did not
    move is not slow-converging. Undefined modules are still chosen, in module order, when fewer than zeta are defined.
    """
    def key(m: str):
        s = similarity[m]
        defined = s is not None and not math.isnan(s)
        return (0, -s, order.index(m)) if defined else (1, 0.0, order.index(m))

    ranked = sorted(order, key=key)
    chosen = set(ranked[:zeta])
    return tuple(m for m in order if m in chosen)


class Adaptive(TwoPhase):
    zeta = Knob(int, 2, "number of slow-converging modules trained in phase 2", min=1)

    def setup(self, ctx: StrategyContext) -> None:
        super().setup(ctx)
        n = len(ctx.modules)
        if not 1 <= self.zeta <= n:
            raise ConfigError(f"--zeta {self.zeta} is out of range: this model has {n} modules, so zeta must be in 1..{n}")

    def select(self, r: int, similarity: Mapping[str, float]) -> tuple[str, ...]:
        return top_zeta(similarity, self.ctx.modules, self.zeta)

    def label(self) -> str:
        return f"a{self.zeta}"

    def estimate_cost(self, ctx: StrategyContext) -> CostEstimate:
        return zeta_cost_bounds(ctx, self.zeta, self.cohort_size(ctx))


def parse_label(label: str) -> dict | None:
    """a<zeta> (the paper's a2, a3)."""
    m = re.fullmatch(r"a(\d+)", label)
    return {"zeta": int(m.group(1))} if m else None


PLUGIN = StrategySpec(
    name="adaptive",
    description="two-phase module-wise FL, phase 2 on the top-zeta modules by cosine similarity (the paper's a2, a3)",
    factory=Adaptive,
    parse_label=parse_label,
    labels=("a3", "a2"),
    rank=50,
)
