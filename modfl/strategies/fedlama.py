"""fedlama: FedLAMA, layer-wise adaptive model aggregation (Lee, Zhang, Avestimehr, AAAI 2023), as the official code does it.

Units. One modfl round = one aggregation period of tau' local training on every cohort client (`--tau-prime`, in local
epochs: the modfl trainer counts epochs, not steps). Each layer l has an interval k_l in {1, phi} counted in rounds.

Round t (1-based) of the run:
  1. if (t - 1) % phi == 0 a phi-block starts: the cohort is (re)sampled, and clients that did not take part in the
     previous block first download the whole global model ("catchup" phase; at t = 1 this is w^0 going down).
  2. every cohort client trains all layers for tau' epochs, starting from its own persisted copy;
  3. S_t = {l : t % k_l == 0}; the cohort uploads S_t only; the server averages it (unweighted by default),
     and sends exactly S_t back down. Un-synced layers never leave the clients.
  4. for l in S_t:  D_l = sum_c p_c ||x_l^c - u_l||^2   (p_c = 1/m, or k_c with --weighted; u_l = sum_c p_c x_l^c)
                    d_tot[l] = D_l / s_l                 (s_l = mean local steps since l was last synchronised)
                    d_eff[l] = d_tot[l] / dim(l)         (per step and per parameter)
  5. if t % phi == 0 and t > warmup: every layer has just synced; reset all k_l to 1, walk the eligible layers in
     ascending d_eff, accumulate A_d += d_tot, A_s += dim, delta = A_d / sum_all d_tot, lambda = A_s / sum_eligible dim,
     set k_l = phi, and stop once (1 - lambda) < delta. The crossing layer stays relaxed (official code);
     `--no-include-crossing` gives the "stop before the crossing" reading instead.

D_l comes from the aggregation moments without holding client tensors: with updates dw_c = x^c - g against any common
base g (the server's copy of l), sum_c p_c ||x^c - u||^2 = sum_c p_c ||dw_c||^2 - ||sum_c p_c dw_c||^2.

Choices (all documented in docs/fedlama.md): a "layer" is a state-dict parameter tensor (official) or a modfl module
(`--granularity module`); only weight-like tensors (>= 2 dims, not a bias) may be relaxed unless `--relax-bias-norm`;
normalisation statistics (running_mean/var) are not layers: with `--buffers follow` they travel whenever a parameter of
the same layer owner syncs (every round at tensor granularity with the official eligibility), with `--buffers local`
they are never averaged (the official FedLAMA solver).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import torch

from modfl.core.numerics import sq_norms64
from modfl.core.params import Knob
from modfl.core.plugins import StrategySpec
from modfl.core.seeding import derive_seed
from modfl.core.strategy import CostEstimate, Phase, PhaseResult, Strategy, StrategyContext
from modfl.errors import ConfigError

NORM_STATISTICS = ("running_mean", "running_var")


# -- the rules, as pure functions ------------------------------------------------------------------------------------------
def layer_discrepancy(spread: float, steps: float, dim: int) -> tuple[float, float]:
    """(d_tot, d_eff): the clients' mean squared distance from their average per local step, and per parameter too."""
    if steps <= 0 or dim <= 0:
        raise ValueError(f"steps and dim must be positive (got steps={steps}, dim={dim})")
    d_tot = spread / steps
    return d_tot, d_tot / dim


def spread_from_moments(mean_sq_norm: float, mean_update: Sequence[torch.Tensor]) -> float:
    """sum_c p_c ||dw_c - G||^2 from sum_c p_c ||dw_c||^2 and G = sum_c p_c dw_c; clamped at 0 against rounding.

    The difference cancels when the clients agree closely, so both terms are float64-accurate: the accumulator's
    sum_c p_c ||dw_c||^2 and ||G||^2 here (`sq_norms64`; docs/fedlama.md, "Precision of the spread").
    """
    g2 = sum(sq_norms64(list(mean_update)))
    return max(0.0, mean_sq_norm - g2)


def assign_intervals(d_eff: Sequence[float], dims: Sequence[int], eligible: Sequence[bool], phi: int,
                     include_crossing: bool = True) -> list[int]:
    """FedLAMA's interval re-adjustment: k_l = phi for the relaxed layers, 1 for all others.

    Eligible layers are taken in ascending d_eff (ties: layer order) until the share of discrepancy relaxed (delta, over
    all layers) exceeds the share of eligible parameters kept (1 - lambda). When every d_tot is 0, delta is taken as 0,
    so nothing ever crosses and every eligible layer is relaxed (the layers do not disagree at all).
    """
    n = len(d_eff)
    if not (len(dims) == len(eligible) == n):
        raise ValueError("d_eff, dims and eligible must have the same length")
    d_tot = [float(d) * int(s) for d, s in zip(d_eff, dims)]
    total_d = sum(d_tot)
    total_size = sum(int(s) for s, e in zip(dims, eligible) if e)
    k = [1] * n
    acc_d = acc_s = 0.0
    for i in sorted(range(n), key=lambda j: (d_eff[j], j)):
        if not eligible[i]:
            continue
        acc_d += d_tot[i]
        acc_s += dims[i]
        delta = acc_d / total_d if total_d > 0 else 0.0
        lam = acc_s / total_size
        crossed = (1.0 - lam) < delta
        if crossed and not include_crossing:
            break
        k[i] = phi
        if crossed:
            break
    return k


def sync_set(t: int, intervals: Sequence[int]) -> list[int]:
    """Indices of the layers averaged at the end of round t (1-based): those with t % k_l == 0."""
    return [i for i, k in enumerate(intervals) if t % k == 0]


def adjusts_after(t: int, phi: int, warmup_rounds: int) -> bool:
    """Intervals are re-assigned at the end of round t (1-based) iff t % phi == 0 and t > warm-up."""
    return t % phi == 0 and t > warmup_rounds


def first_adjustment(phi: int, warmup_rounds: int) -> int:
    """The first round (1-based) after which intervals can differ from 1."""
    return (warmup_rounds // phi + 1) * phi


def is_norm_statistic(key: str) -> bool:
    return key.rsplit(".", 1)[-1] in NORM_STATISTICS


def is_weight_like(key: str, shape: Sequence[int] | None) -> bool:
    """The torch counterpart of the official code's TF `kernel` variables: conv/linear/sparse-conv weight tensors.

    A bias (named `bias`, whatever its shape) and 1-d tensors (BatchNorm/LayerNorm gamma and beta) are not. With the
    shape unknown (cost estimates before a run), every non-bias tensor counts, which can only loosen a bound.
    """
    if key.rsplit(".", 1)[-1] == "bias":
        return False
    return shape is None or len(shape) >= 2


@dataclass(frozen=True)
class Layer:
    name: str
    keys: tuple[str, ...]            # parameter tensors whose discrepancy defines the layer


def build_layers(ctx: StrategyContext, granularity: str) -> tuple[list[Layer], dict[str, tuple[int, ...]]]:
    """The FedLAMA layers of a model, and for each travelling normalisation statistic the layers it follows."""
    params = [k for k in ctx.key_bytes if not is_norm_statistic(k)]
    buffers = [k for k in ctx.key_bytes if is_norm_statistic(k)]
    if granularity == "tensor":
        layers = [Layer(k, (k,)) for k in params]
        owner = {}
        for i, k in enumerate(params):
            owner.setdefault(k.rsplit(".", 1)[0], []).append(i)
        follows = {b: tuple(owner.get(b.rsplit(".", 1)[0], ())) for b in buffers}
    else:
        by_mod: dict[str, list[str]] = {}
        for k in params:
            by_mod.setdefault(ctx.key_module[k], []).append(k)
        layers = [Layer(m, tuple(by_mod[m])) for m in ctx.modules if m in by_mod]
        index = {lay.name: i for i, lay in enumerate(layers)}
        follows = {b: ((index[ctx.key_module[b]],) if ctx.key_module[b] in index else ()) for b in buffers}
    return layers, follows


# -- the strategy ---------------------------------------------------------------------------------------------------------------
class FedLAMA(Strategy):
    tau_prime = Knob(int, None, "base aggregation interval tau' in local epochs = one round (default: --local-epochs)",
                     min=1)
    phi = Knob(int, 2, "interval increase factor: relaxed layers sync every phi rounds (phi = 1 would never relax a "
               "layer; the paper uses 2)", min=2)
    warmup_rounds = Knob(int, 6, "no interval adjustment in rounds 1..N (official: 6)", min=0)
    include_crossing = Knob(bool, True, "relax the layer at which delta crosses 1-lambda (official); "
                            "--no-include-crossing stops before it")
    relax_bias_norm = Knob(bool, False, "let biases and norm gamma/beta be relaxed too (official: never)")
    weighted = Knob(bool, False, "average with sample-count weights instead of the official unweighted mean")
    granularity = Knob(str, "tensor", "a FedLAMA layer is a state-dict tensor (official) or a modfl module",
                       choices=("tensor", "module"))
    buffers = Knob(str, "follow", "BatchNorm statistics: follow their layer's syncs, or stay local (official solver)",
                   choices=("follow", "local"))
    clients_per_round = Knob(int, None, "cohort size m, re-sampled every phi rounds (default: all clients)", min=1)

    def __init__(self, **params):
        super().__init__(**params)
        self.layers: list[Layer] = []
        self.follows: dict[str, tuple[int, ...]] = {}
        self._reset_state()

    def _reset_state(self) -> None:
        n = len(self.layers)
        self.intervals = [1] * n
        self.d_tot = [0.0] * n
        self.d_eff = [0.0] * n
        self.steps_since = [0.0] * n
        self.syncs = [0] * n
        self.dims = [0] * n
        self.shapes: dict[str, list[int]] = {}
        self.cohort: list[int] = []
        self.last_cohort: list[int] = []      # took part in the last round, so hold the full model at a block start
        self.history: list[dict] = []         # per round: synced layer indices; at adjustments: delta, lambda, relaxed

    def setup(self, ctx: StrategyContext) -> None:
        super().setup(ctx)
        if self.tau_prime is None:
            self.tau_prime = ctx.local_epochs
        if self.clients_per_round is not None and self.clients_per_round > ctx.num_clients:
            raise ConfigError(f"fedlama: --clients-per-round {self.clients_per_round} exceeds the federation's "
                              f"{ctx.num_clients} clients; use at most {ctx.num_clients}")
        self.layers, self.follows = build_layers(ctx, self.granularity)
        if not self.layers:
            raise ConfigError("fedlama: the model has no travelling parameter tensors to aggregate")
        self._reset_state()
        known = getattr(ctx, "key_shapes", None)       # when the engine states shapes up front
        if known:
            self.shapes = {k: list(known[k]) for k in ctx.key_bytes if k in known}
            self.dims = [sum(math.prod(self.shapes[k]) for k in lay.keys) for lay in self.layers]

    # -- what moves when ------------------------------------------------------------------------------------------------------
    def eligible(self, shapes: Mapping[str, Sequence[int]] | None = None) -> list[bool]:
        shapes = self.shapes if shapes is None else shapes
        if self.relax_bias_norm:
            return [True] * len(self.layers)
        return [any(is_weight_like(k, shapes.get(k)) for k in lay.keys) for lay in self.layers]

    def sync_keys(self, synced: Sequence[int]) -> tuple[str, ...]:
        """Travelling keys averaged with the layers `synced` (their parameters, and the statistics that follow them)."""
        chosen = set(synced)
        keys = {k for i in chosen for k in self.layers[i].keys}
        if self.buffers == "follow":
            keys |= {b for b, owners in self.follows.items() if not owners or chosen.intersection(owners)}
        return tuple(k for k in self.ctx.key_bytes if k in keys)      # state-dict order

    def _cohort_for_block(self, block: int) -> list[int]:
        n, m = self.ctx.num_clients, self.clients_per_round
        if m is None or m >= n:
            return list(range(n))
        rng = np.random.default_rng(derive_seed(self.ctx.seed, "fedlama-cohort", block))
        return sorted(int(c) for c in rng.choice(n, size=m, replace=False))

    def begin_round(self, r: int) -> Phase:
        if r % self.phi == 0:
            self.cohort = self._cohort_for_block(r // self.phi)
            # the previous block ended with every layer synced: only clients outside its cohort hold a stale model
            newcomers = tuple(c for c in self.cohort if c not in self.last_cohort)
            if newcomers and len(newcomers) < len(self.cohort):
                # nothing trains (train is empty), so the one epoch is a formality
                return Phase("catchup", train=(), upload=(), download=self.ctx.modules, local_epochs=1,
                             clients=newcomers, apply=False)
            return self._sync_phase(r, download_all=bool(newcomers))
        return self._sync_phase(r, download_all=False)

    def _sync_phase(self, r: int, download_all: bool) -> Phase:
        keys = self.sync_keys(sync_set(r + 1, self.intervals))
        # clients send values, not updates: a relaxed layer's copies drifted apart on the clients, so the phase start
        # is no common base; the server forms x_c - w against its own copy (docs/fedlama.md)
        return Phase("sync", train=self.ctx.modules, upload=(), upload_keys=keys, broadcast_keys=keys,
                     download=self.ctx.modules if download_all else (), local_epochs=self.tau_prime,
                     clients=None if len(self.cohort) == self.ctx.num_clients else tuple(self.cohort),
                     weighting="samples" if self.weighted else "uniform", similarity=False, upload_values=True)

    def end_phase(self, r: int, phase: Phase, result: PhaseResult) -> Phase | None:
        if phase.name == "catchup":
            return self._sync_phase(r, download_all=False)
        t = r + 1
        self.last_cohort = list(result.participants)
        for k, v in result.update.items():
            self.shapes.setdefault(k, list(v.shape))
        steps = self._round_steps(result)
        synced = sync_set(t, self.intervals)
        for i in range(len(self.layers)):
            self.steps_since[i] += steps
        for i in synced:
            lay = self.layers[i]
            if not self.dims[i]:
                self.dims[i] = sum(math.prod(self.shapes[k]) for k in lay.keys)
            mean_sq = sum(result.key_sq_norm_weighted[k] for k in lay.keys)
            spread = spread_from_moments(mean_sq, [result.update[k] for k in lay.keys])
            self.d_tot[i], self.d_eff[i] = layer_discrepancy(spread, self.steps_since[i], self.dims[i])
            self.steps_since[i] = 0.0
            self.syncs[i] += 1
        row: dict = {"round": r, "synced": synced, "cohort": list(result.participants)}
        if adjusts_after(t, self.phi, self.warmup_rounds):
            self._adjust(row)
        self.history.append(row)
        return None

    def _round_steps(self, result: PhaseResult) -> float:
        """Mean local steps of this round over the cohort (weighted like the mean); tau' epochs if a client is silent."""
        cm = result.client_metrics
        steps = [cm.get(c, {}).get("steps") for c in result.participants]
        if not steps or any(not s or s <= 0 for s in steps):
            return float(self.tau_prime)
        if self.weighted:
            w = [cm[c].get("samples", 1) for c in result.participants]
            return float(sum(s * x for s, x in zip(steps, w)) / sum(w))
        return float(sum(steps) / len(steps))

    def _adjust(self, row: dict) -> None:
        elig = self.eligible()
        self.intervals = assign_intervals(self.d_eff, self.dims, elig, self.phi, self.include_crossing)
        relaxed = [i for i, k in enumerate(self.intervals) if k > 1]
        total_d = sum(self.d_tot)
        size = sum(d for d, e in zip(self.dims, elig) if e)
        row["relaxed"] = relaxed
        row["delta"] = (sum(self.d_tot[i] for i in relaxed) / total_d) if total_d > 0 else 0.0
        row["lambda"] = (sum(self.dims[i] for i in relaxed) / size) if size else 0.0
        row["d_eff"] = list(self.d_eff)

    # -- cost ------------------------------------------------------------------------------------------------------------------------
    def estimate_cost(self, ctx: StrategyContext) -> CostEstimate:
        """Bounds on the run's bytes: intervals adapt to the measured discrepancy, so the cost is known only after it."""
        if self.ctx is not ctx:          # a dry run (modfl cost): plan on a fresh instance, keep this one's state
            probe = FedLAMA(**self.params)
            probe.setup(ctx)
            return probe.estimate_cost(ctx)
        n, R, phi = ctx.num_clients, ctx.rounds, self.phi
        m = min(self.clients_per_round or n, n)
        kb = ctx.key_bytes
        everything = list(range(len(self.layers)))
        full = sum(kb[k] for k in self.sync_keys(everything))

        def saving(relaxed: Sequence[int]) -> int:
            kept = [i for i in everything if i not in set(relaxed)]
            return full - sum(kb[k] for k in self.sync_keys(kept))

        elig = [i for i, e in enumerate(self.eligible()) if e]
        a = first_adjustment(phi, self.warmup_rounds)
        partial_rounds = sum(1 for t in range(a + 1, R + 1) if t % phi != 0)
        max_save = saving(elig) if elig else 0
        min_save = min(saving([i]) for i in elig) if (elig and self.include_crossing) else 0
        w = ctx.model_bytes
        per_client_low = 2 * (R * full - partial_rounds * max_save)
        per_client_high = 2 * (R * full - partial_rounds * min_save)
        later_blocks = max(0, math.ceil(R / phi) - 1) if R else 0
        catchup_high = later_blocks * min(m, n - m) * w
        low = m * per_client_low + (m * w if R else 0)
        high = m * per_client_high + (m * w if R else 0) + catchup_high
        shapes_known = bool(self.shapes)
        if partial_rounds:
            note = (f"intervals adapt to the measured layer discrepancy, so the cost can only be bounded in advance: "
                    f"every layer syncs in rounds 1..{min(a, R)} and in every round divisible by {phi}; in the "
                    f"other {partial_rounds} round(s) the relaxed layers stay local (low: all eligible layers "
                    f"relaxed, high: {'the smallest one' if self.include_crossing else 'none'})")
        else:
            note = (f"with {R} round(s), warm-up {self.warmup_rounds} and phi {phi}, every layer syncs in every round "
                    "(no round is left in which a relaxed layer could stay local)")
        if m < n:
            note += f"; up to {min(m, n - m)} re-joining client(s) per block download the full model"
        if not shapes_known:
            note += "; tensor shapes are unknown before the run, so every non-bias tensor counts as eligible"
        return CostEstimate(low, high, low == high,
                            "m|w| + sum_r sum_{l in S_r} 2m|l|, S_r = {l : r % k_l == 0}", note=note)

    # -- resume -------------------------------------------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"intervals": self.intervals, "d_tot": self.d_tot, "d_eff": self.d_eff, "steps_since": self.steps_since,
                "syncs": self.syncs, "dims": self.dims, "shapes": self.shapes, "cohort": self.cohort,
                "last_cohort": self.last_cohort, "history": self.history, "layers": [lay.name for lay in self.layers]}

    def load_state_dict(self, state: dict) -> None:
        if state.get("layers") != [lay.name for lay in self.layers]:
            raise ConfigError("fedlama: the checkpoint's layers differ from this model's (another model or "
                              "--granularity); resume with the run's own configuration")
        for name in ("intervals", "d_tot", "d_eff", "steps_since", "syncs", "dims", "cohort", "last_cohort", "history"):
            setattr(self, name, list(state[name]))
        self.shapes = {k: list(v) for k, v in state["shapes"].items()}

    def layer_report(self) -> list[dict]:
        """Per layer: name, dim, eligibility, interval, syncs so far and the last d_eff (for docs and debugging)."""
        elig = self.eligible()
        return [{"layer": lay.name, "dim": self.dims[i], "eligible": elig[i], "interval": self.intervals[i],
                 "syncs": self.syncs[i], "d_eff": self.d_eff[i]} for i, lay in enumerate(self.layers)]

    def label(self) -> str:
        return "fedlama"


PLUGIN = StrategySpec(
    name="fedlama",
    description="FedLAMA: layer-wise aggregation intervals tau' or phi*tau' from the layers' discrepancy (Lee et al.)",
    factory=FedLAMA,
    parse_label=lambda label: {} if label == "fedlama" else None,
    labels=("fedlama",),
    rank=30,
)
