"""FedAvg (McMahan et al.): every round, all clients train the full model for tau local epochs.

    w^{r+1} = w^r + sum_c k_c dw_c^{r+1},   k_c = |D_c| / sum_j |D_j|

Bytes: w^0 goes down once (n|w|); each round every client uploads dw_c (n|w|) and receives w^{r+1} (n|w|):
C = n|w|(2R + 1). With `--clients-per-round m` < n each round's m sampled clients download w^r and upload dw_c, and
nothing is broadcast: C = 2Rm|w| (strategies/sampling.py). The paper's t1 and t2 are tau = 1 and 2. S_m is computed too (the paper's module analysis runs on FedAvg).
"""

from __future__ import annotations

import re

from modfl.core.params import Knob
from modfl.core.plugins import StrategySpec
from modfl.core.strategy import CostEstimate, Phase, PhaseResult, Strategy, StrategyContext
from modfl.strategies.sampling import ClientSampling


class FedAvg(ClientSampling, Strategy):
    tau = Knob(int, None, "local epochs per round (default: --local-epochs)", min=1)
    similarity = Knob(bool, True, "compute module-wise similarity S_m each round (analysis)")

    def setup(self, ctx: StrategyContext) -> None:
        super().setup(ctx)
        if self.tau is None:
            self.tau = ctx.local_epochs
        self.check_sampling(ctx)

    def begin_round(self, r: int) -> Phase:
        mods = self.ctx.modules
        if self.sampling(self.ctx):
            return Phase("full", train=mods, upload=mods, download=mods, local_epochs=self.tau,
                         similarity=self.similarity, clients=self.cohort(self.ctx, r, "full"))
        return Phase("full", train=mods, upload=mods, download=mods if r == 0 else (), local_epochs=self.tau,
                     similarity=self.similarity, broadcast_after=mods)

    def end_phase(self, r: int, phase: Phase, result: PhaseResult) -> Phase | None:
        return None

    def label(self) -> str:
        return f"t{self.tau}"

    def estimate_cost(self, ctx: StrategyContext) -> CostEstimate:
        n, w, R = ctx.num_clients, ctx.model_bytes, ctx.rounds
        if self.sampling(ctx):
            c = 2 * R * self.cohort_size(ctx) * w
            return CostEstimate(c, c, True, "2Rm|w|")
        c = n * w * (2 * R + 1)
        return CostEstimate(c, c, True, "n|w|(2R+1)")


def parse_label(label: str) -> dict | None:
    """t<tau> (the paper's t1, t2)."""
    m = re.fullmatch(r"t(\d+)", label)
    return {"tau": int(m.group(1))} if m else None


PLUGIN = StrategySpec(
    name="fedavg",
    description="FedAvg: full model every round, tau local epochs (the paper's t1, t2)",
    factory=FedAvg,
    parse_label=parse_label,
    labels=("t1", "t2"),
    rank=20,
)
