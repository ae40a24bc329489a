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
from typing import Mapping, Sequence

from modfl.core.params import Knob
from modfl.core.strategy import Phase, PhaseResult, Strategy, StrategyContext


class TwoPhase(Strategy):
    """Subclasses implement `select` and declare their own knobs as class attributes (see `modfl.core.params.Knob`);
    `tau1`/`tau2` and `similarity_buffers` are inherited."""

    tau1 = Knob(int, None, "phase-1 local epochs (default: --local-epochs)", min=1)
    tau2 = Knob(int, None, "phase-2 local epochs (default: --local-epochs)", min=1)
    # phase "full" asks for S_m over the trainable parameters; True adds the floating-point buffers
    similarity_buffers = Knob(bool, False, "let S_m cover the floating-point buffers (BatchNorm running statistics) "
                              "too, not only the trainable parameters")

    def __init__(self, **params):
        super().__init__(**params)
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


def two_phase_cost(ctx: StrategyContext, selected_bytes: int | Sequence[int]) -> int:
    """C = 2nR(|w| + |w[M~]|) + n|w| for a fixed selection of `selected_bytes` bytes, or, given one size per round
    (a selection that changes every round), C = 2n sum_r (|w| + |w[M~^r]|) + n|w|."""
    n, w, R = ctx.num_clients, ctx.model_bytes, ctx.rounds
    if isinstance(selected_bytes, int):
        return 2 * n * R * (w + selected_bytes) + n * w
    sizes = list(selected_bytes)
    if len(sizes) != R:
        raise ValueError(f"two_phase_cost: {len(sizes)} per-round sizes given for {R} rounds")
    return 2 * n * (R * w + sum(sizes)) + n * w


def zeta_subset_bytes(ctx: StrategyContext, zeta: int) -> tuple[int, int]:
    """(smallest, largest) bytes of any zeta-module subset: the sums of the zeta smallest and the zeta largest
    modules (a sort, O(M log M), instead of enumerating C(M, zeta) subsets)."""
    sizes = sorted(ctx.module_bytes[m] for m in ctx.modules)
    z = min(zeta, len(sizes))
    return sum(sizes[:z]), sum(sizes[len(sizes) - z:])


def zeta_cost_bounds(ctx: StrategyContext, zeta: int):
    """The cost bound of a two-phase method whose phase 2 trains some zeta modules chosen per round."""
    from modfl.core.strategy import CostEstimate
    lo_b, hi_b = zeta_subset_bytes(ctx, zeta)
    lo, hi = two_phase_cost(ctx, lo_b), two_phase_cost(ctx, hi_b)
    return CostEstimate(lo, hi, lo == hi, "2nR(|w|+|w[M~]|)+n|w|",
                        note="M~ is chosen each round, so the cost lies between the smallest and the largest "
                             "zeta-module subset (zeta = the method's number)")
