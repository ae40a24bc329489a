"""Rules that hold every update of a phase (docs/architecture.md, "Robust aggregation"):

- `median`: the coordinate-wise median of the n updates (unweighted; an even n takes the midpoint of the two middle
  values, as numpy does).
- `trimmed:B`: per coordinate, drop the t = floor(B n) smallest and t largest values, average the rest (unweighted;
  0 <= B < 0.5).
- `krum:F[:M]`: multi-Krum. Each update's score is the sum of its squared distances to its n - F - 2 nearest others;
  the M (default n - F) lowest scores are kept (ties: the lower client id) and averaged with the phase's weights
  (sample counts, or uniform). Needs n >= 2F + 3.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from modfl.core.aggregator import Aggregator, AggregatorError
from modfl.core.held import CombinedAggregation, columnwise
from modfl.core.plugins import AggregatorSpec


class HeldRule(Aggregator):
    """A rule over the held updates: `combine(held)` gives (G in the row layout, normalised weights, info)."""

    holds_updates = True

    def start(self, modules, template, *, similarity, weighting, similarity_keys, clients):
        return CombinedAggregation(self.combine, modules, template, similarity=similarity, weighting=weighting,
                                   similarity_keys=similarity_keys, clients=clients)

    def combine(self, held: CombinedAggregation):
        raise NotImplementedError


def _median_cols(block: torch.Tensor) -> torch.Tensor:
    s = block.sort(dim=0).values
    n = s.shape[0]
    if n % 2:
        return s[n // 2]
    # the midpoint in float64 (exact for two float32 values), rounded once: numpy's median of the same values
    return ((s[n // 2 - 1].double() + s[n // 2].double()) / 2).float()


class Median(HeldRule):
    name = "median"

    def combine(self, held):
        n = held.count
        return columnwise(held.held(), _median_cols), [1.0 / n] * n, {}


class Trimmed(HeldRule):
    name = "trimmed"

    def __init__(self, beta: float):
        self.beta = beta

    def spec(self) -> str:
        return f"trimmed:{self.beta:g}"

    def trim(self, n: int) -> int:
        """Values dropped from each side of a coordinate (floor(beta n), guarded against 0.1 * 30 = 2.9999...)."""
        return math.floor(self.beta * n + 1e-9)

    def combine(self, held):
        n = held.count
        t = self.trim(n)

        def cols(block):
            return block.sort(dim=0).values[t:n - t].double().sum(0).div(n - 2 * t).float()
        return columnwise(held.held(), cols), [1.0 / n] * n, {"trimmed_per_side": t}


def pairwise_sq_distances(rows: torch.Tensor, chunk: int = 1 << 14) -> torch.Tensor:
    """n x n float64 squared Euclidean distances, from the differences themselves (no |x|^2 + |y|^2 - 2xy cancellation)."""
    n = rows.shape[0]
    d2 = torch.zeros(n, n, dtype=torch.float64)
    for i in range(0, rows.shape[1], chunk):
        c = rows[:, i:i + chunk].double()
        d2 += torch.cdist(c, c, compute_mode="donot_use_mm_for_euclid_dist").square()
    return d2


class Krum(HeldRule):
    name = "krum"

    def __init__(self, f: int, m: int | None = None):
        self.f, self.m = f, m

    def spec(self) -> str:
        return f"krum:{self.f}" + (f":{self.m}" if self.m is not None else "")

    def min_clients(self) -> int:
        return max(2 * self.f + 3, self.m or 0)

    def select(self, rows: torch.Tensor) -> list[int]:
        """Row indices of the M lowest Krum scores, in row order (ties: the lower row)."""
        n = rows.shape[0]
        if n < self.min_clients():
            raise AggregatorError(f"krum:{self.f} needs at least {self.min_clients()} updates, the phase has {n}")
        d2 = pairwise_sq_distances(rows).numpy()
        np.fill_diagonal(d2, np.inf)              # an update is not its own neighbour
        totals = np.sort(d2, axis=1)[:, : n - self.f - 2].sum(axis=1).tolist()
        keep = sorted(range(n), key=lambda i: (totals[i], i))[: self.m or n - self.f]
        return sorted(keep)

    def combine(self, held):
        rows = held.held()
        keep = self.select(rows)
        a = held.raw_weights()
        total = sum(a[i] for i in keep)
        w = [a[i] / total if i in keep else 0.0 for i in range(held.count)]
        g = torch.zeros(held.width, dtype=torch.float64)
        for i in keep:
            g.add_(rows[i].double(), alpha=w[i])
        return g.float(), w, {"selected": [held.ids[i] for i in keep]}


def _no_arg(name: str, rule: Aggregator):
    def factory(arg):
        if arg is not None:
            raise AggregatorError(f"{name} takes no argument; write --aggregate {name}")
        return rule
    return factory


def _trimmed(arg: str | None) -> Aggregator:
    try:
        beta = float(arg) if arg is not None else math.nan
    except ValueError:
        beta = math.nan
    if not 0 <= beta < 0.5:
        raise AggregatorError("give the share trimmed from each side, 0 <= B < 0.5, e.g. --aggregate trimmed:0.1")
    return Trimmed(beta)


def _krum(arg: str | None) -> Aggregator:
    parts = (arg or "").split(":")
    if not all(p.isdigit() for p in parts) or len(parts) > 2 or (len(parts) == 2 and int(parts[1]) < 1):
        raise AggregatorError("give the attackers tolerated F (and optionally how many updates M are kept), e.g. "
                              "--aggregate krum:1 or krum:1:3")
    return Krum(int(parts[0]), int(parts[1]) if len(parts) == 2 else None)


MEDIAN_PLUGIN = AggregatorSpec("median", "coordinate-wise median (holds every update)", _no_arg("median", Median()))
TRIMMED_PLUGIN = AggregatorSpec("trimmed", "coordinate-wise trimmed mean, B per side (holds every update)", _trimmed,
                                arg_help="B, the share trimmed from each side (0 <= B < 0.5)")
KRUM_PLUGIN = AggregatorSpec("krum", "multi-Krum: the mean of the M updates nearest their neighbours (holds every "
                             "update)", _krum, arg_help="F[:M], attackers tolerated and updates kept (M = n - F)")
