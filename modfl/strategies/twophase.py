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
With `--clients-per-round m` < n each phase draws its own m clients (strategies/sampling.py): phase "full" sends them
w^r, phase "partial" w^{r+1/2}, and nothing is broadcast: C = Rm(3|w| + |w[M~]|).
"""

from __future__ import annotations

from abc import abstractmethod
from typing import Mapping, Sequence

from modfl.core.params import Knob
from modfl.core.strategy import Phase, PhaseResult, Strategy, StrategyContext
from modfl.strategies.sampling import ClientSampling


class TwoPhase(ClientSampling, Strategy):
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
        self.check_sampling(ctx)

    @abstractmethod
    def select(self, r: int, similarity: Mapping[str, float]) -> tuple[str, ...]:
        """The modules M~^r that phase 2 trains, in partition order."""

    def begin_round(self, r: int) -> Phase:
        mods = self.ctx.modules
        sampled = self.sampling(self.ctx)
        return Phase("full", train=mods, upload=mods, download=mods if r == 0 or sampled else (),
                     local_epochs=self.tau1, similarity=True, similarity_buffers=self.similarity_buffers,
                     clients=self.cohort(self.ctx, r, "full"))

    def end_phase(self, r: int, phase: Phase, result: PhaseResult) -> Phase | None:
        if phase.name != "full":
            return None
        chosen = self.select(r, result.similarity)
        self.history.append({"round": r, "similarity": dict(result.similarity), "selected": list(chosen)})
        # with sampling the next round's cohort downloads the whole model, so nothing is broadcast
        return Phase("partial", train=chosen, upload=chosen, download=self.ctx.modules, local_epochs=self.tau2,
                     broadcast_after=() if self.sampling(self.ctx) else chosen,
                     clients=self.cohort(self.ctx, r, "partial"))

    def state_dict(self) -> dict:
        return {"history": self.history}

    def load_state_dict(self, state: dict) -> None:
        self.history = list(state.get("history", []))


def two_phase_cost(ctx: StrategyContext, selected_bytes: int | Sequence[int], sampled: int | None = None) -> int:
    """C = 2nR(|w| + |w[M~]|) + n|w| for a fixed selection of `selected_bytes` bytes, or, given one size per round
    (a selection that changes every round), C = 2n sum_r (|w| + |w[M~^r]|) + n|w|. `sampled` m < n (client sampling
    per phase): C = m sum_r (3|w| + |w[M~^r]|)."""
    n, w, R = ctx.num_clients, ctx.model_bytes, ctx.rounds
    sizes = [selected_bytes] * R if isinstance(selected_bytes, int) else list(selected_bytes)
    if len(sizes) != R:
        raise ValueError(f"two_phase_cost: {len(sizes)} per-round sizes given for {R} rounds")
    if sampled is not None and sampled < n:
        return sampled * (3 * R * w + sum(sizes))
    return 2 * n * (R * w + sum(sizes)) + n * w


def zeta_subset_bytes(ctx: StrategyContext, zeta: int) -> tuple[int, int]:
    """(smallest, largest) bytes of any zeta-module subset: the sums of the zeta smallest and the zeta largest
    modules (a sort, O(M log M), instead of enumerating C(M, zeta) subsets)."""
    sizes = sorted(ctx.module_bytes[m] for m in ctx.modules)
    z = min(zeta, len(sizes))
    return sum(sizes[:z]), sum(sizes[len(sizes) - z:])


def zeta_cost_bounds(ctx: StrategyContext, zeta: int, sampled: int | None = None):
    """The cost bound of a two-phase method whose phase 2 trains some zeta modules chosen per round (`sampled`: the
    cohort size m of client sampling, if any)."""
    from modfl.core.strategy import CostEstimate
    lo_b, hi_b = zeta_subset_bytes(ctx, zeta)
    lo, hi = two_phase_cost(ctx, lo_b, sampled), two_phase_cost(ctx, hi_b, sampled)
    formula = "Rm(3|w|+|w[M~]|)" if sampled is not None and sampled < ctx.num_clients else "2nR(|w|+|w[M~]|)+n|w|"
    return CostEstimate(lo, hi, lo == hi, formula,
                        note="M~ is chosen each round, so the cost lies between the smallest and the largest "
                             "zeta-module subset (zeta = the method's number)")
