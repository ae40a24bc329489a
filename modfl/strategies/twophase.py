"""The paper's two-phase module-wise round (Algorithm 1), shared by `static` and `adaptive`.

Round r:
  phase "full":    clients train all modules M for tau1 epochs and upload dw_c; the server forms
                   w^{r+1/2} = w^r + sum_c k_c dw_c and S_m^r for every module.
  selection:       M~^r = selector(S^r)   (fixed set for static; top-zeta by S_m for adaptive; S_m over the trainable
                   parameters, or parameters and floating-point buffers with similarity_buffers)
  phase "partial": the server sends w^{r+1/2} (full), clients train only M~^r for tau2 epochs and upload dw_c[M~^r];
                   w^{r+1}[M~^r] = w^{r+1/2}[M~^r] + sum_c k_c dw_c[M~^r]; finally only w^{r+1}[M~^r] goes down, and
                   clients rebuild w^{r+1} from w^{r+1/2} and that part.
Only round 0's first phase sends the full w^0 down. Bytes: C = 2nR(|w| + |w[M~]|) + n|w| (|w[M~]| per round).
"""

from __future__ import annotations

from abc import abstractmethod
from typing import Mapping

from modfl.core.strategy import Phase, PhaseResult, Strategy, StrategyContext


class TwoPhase(Strategy):
    def __init__(self, tau1: int | None = None, tau2: int | None = None, similarity_buffers: bool = False, **params):
        super().__init__(tau1=tau1, tau2=tau2, similarity_buffers=similarity_buffers, **params)
        self.tau1, self.tau2 = tau1, tau2
        # phase "full" asks for S_m over the trainable parameters; True adds the floating-point buffers
        self.similarity_buffers = bool(similarity_buffers)
        self.history: list[dict] = []      # per round: S_m and the selected set (for reports and resume)

    def setup(self, ctx: StrategyContext) -> None:
        super().setup(ctx)
        self.tau1 = self.tau1 or ctx.local_epochs
        self.tau2 = self.tau2 or ctx.local_epochs

    @abstractmethod
    def select(self, r: int, similarity: Mapping[str, float]) -> tuple[str, ...]:
        """The modules M~^r that phase 2 trains, in partition order."""

    def begin_round(self, r: int) -> Phase:
        mods = self.ctx.modules
        return Phase("full", train=mods, upload=mods, download=mods if r == 0 else (), local_epochs=self.tau1,
                     similarity=True, similarity_buffers=self.similarity_buffers)

    def end_phase(self, r: int, phase: Phase, result: PhaseResult) -> Phase | None:
        if phase.name != "full":
            return None
        chosen = self.select(r, result.similarity)
        self.history.append({"round": r, "similarity": dict(result.similarity), "selected": list(chosen)})
        return Phase("partial", train=chosen, upload=chosen, download=self.ctx.modules, local_epochs=self.tau2,
                     broadcast_after=chosen)

    def state_dict(self) -> dict:
        return {"history": self.history}

    def load_state_dict(self, state: dict) -> None:
        self.history = list(state.get("history", []))


def two_phase_cost(ctx: StrategyContext, selected_bytes: int) -> int:
    n, w, R = ctx.num_clients, ctx.model_bytes, ctx.rounds
    return 2 * n * R * (w + selected_bytes) + n * w
