"""Holding a phase's updates, for aggregation rules that need all of them at once (median, trimmed mean, Krum, a clip
bound taken from the phase's median norm; docs/architecture.md, "Robust aggregation").

`HeldUpdates` keeps every accepted update as one float32 row of an n x D matrix (D = the phase's uploaded elements;
n x D x 4 bytes, which `modfl.core.aggregator.check_phase` compares with the memory available before the phase). The
row layout puts each module's keys together, those S_m counts first, so a module's S_m share is one slice. Updates
come through the accumulator's own checks (`check_update`, `check_finite`): a NaN/Inf never reaches a rule.

`result(G, weights, info)` turns the change a rule chose into an `AggregateResult` measured against that change:

    S_m     = (1/n) sum_c cos(G_m, dw_{c,m})        over every accepted update (a zero-norm one counts 0)
    sqw_k   = sum_c k_c ||dw_{c,k} - G_k||^2 + ||G_k||^2
    sqm_k   = (1/n) sum_c ||dw_{c,k}||^2

with k_c the rule's normalised weights, so FedLAMA's spread sqw - ||G||^2 is the weighted spread of the clients about
the change actually applied (for the weighted mean it is exactly the accumulator's sum_c k_c ||dw_{c,k}||^2). Norms and
dot products are float64-accurate (`modfl.core.numerics`).
"""

from __future__ import annotations

import math
from typing import Callable, Collection, Mapping, Sequence

import torch

from modfl.core.accumulator import AggregateResult, check_finite, check_update
from modfl.core.numerics import SqNorms, dot_sum64

#: columns per pass of a column-wise rule (n x CHUNK float32 values sorted at a time)
CHUNK = 1 << 14


class HeldUpdates:
    """A phase's accepted updates, one float32 row each, in ascending client-id order (see the module docstring)."""

    def __init__(self, modules: Mapping[str, Sequence[str]], template: Mapping[str, torch.Tensor], *,
                 similarity: bool, weighting: str, similarity_keys: Collection[str] | None, clients: int):
        if weighting not in ("samples", "uniform"):
            raise ValueError(f"weighting must be 'samples' or 'uniform', not {weighting!r}")
        self.modules = {m: list(ks) for m, ks in modules.items() if ks}
        every = [k for ks in self.modules.values() for k in ks]
        counted = set(every) if similarity_keys is None else set(similarity_keys)
        self.similarity, self.weighting = similarity, weighting
        self.shape = {k: tuple(template[k].shape) for k in every}
        self.dtype = {k: template[k].dtype for k in every}
        self.keys: list[str] = []
        self.key_slice: dict[str, tuple[int, int]] = {}
        self.sim_slice: dict[str, tuple[int, int]] = {}       # module -> its S_m keys' columns
        self.module_slice: dict[str, tuple[int, int]] = {}    # module -> all its columns
        pos = 0
        for m, ks in self.modules.items():
            start = pos
            for first in (True, False):
                for k in (k for k in ks if (k in counted) == first):
                    n = math.prod(self.shape[k])
                    self.keys.append(k)
                    self.key_slice[k] = (pos, pos + n)
                    pos += n
                if first:
                    self.sim_slice[m] = (start, pos)
            self.module_slice[m] = (start, pos)
        self.width = pos
        self.rows = torch.empty(clients, pos, dtype=torch.float32)
        self.ids: list[int] = []
        self.samples: list[int] = []
        self.sq: list[dict[str, float]] = []                  # per held update, its float64-accurate ||dw_k||^2
        self._norms = SqNorms([self.key_slice[k][1] - self.key_slice[k][0] for k in self.keys])

    @property
    def count(self) -> int:
        return len(self.ids)

    def add(self, client_id: int, num_samples: int, update: Mapping[str, torch.Tensor]) -> None:
        if self.ids and client_id <= self.ids[-1]:
            raise RuntimeError(f"updates must arrive in ascending client id order (got {client_id} after "
                               f"{self.ids[-1]})")
        check_update(client_id, num_samples, update, self.keys, self.shape, self.dtype)
        sq = dict(zip(self.keys, self._norms([update[k] for k in self.keys])))
        check_finite(client_id, self.keys, sq)
        if self.count == self.rows.shape[0]:
            raise RuntimeError(f"more updates than the {self.rows.shape[0]} this phase was planned for")
        row = self.rows[self.count]
        for k in self.keys:
            s, e = self.key_slice[k]
            row[s:e].copy_(update[k].reshape(-1))
        self.ids.append(client_id)
        self.samples.append(num_samples)
        self.sq.append(sq)

    def held(self) -> torch.Tensor:
        """The n x D matrix of the updates added so far."""
        if not self.ids:
            raise RuntimeError("no client updates were added")
        return self.rows[: self.count]

    def raw_weights(self) -> list[float]:
        """a_c per held update: its sample count, or 1 for the phase's uniform weighting."""
        return [float(n) if self.weighting == "samples" else 1.0 for n in self.samples]

    def as_update(self, row: torch.Tensor) -> dict[str, torch.Tensor]:
        """A row (or a G of the row layout) as {key: tensor of the key's shape} views."""
        return {k: row[s:e].view(self.shape[k]) for k, (s, e) in self.key_slice.items()}

    def module_norms(self, i: int) -> dict[str, float]:
        """||dw_{i,m}|| over every uploaded key of each module (held update i)."""
        return {m: math.sqrt(sum(self.sq[i][k] for k in ks)) for m, ks in self.modules.items()}

    def result(self, g: torch.Tensor, weights: Sequence[float], info: dict | None = None) -> AggregateResult:
        """The `AggregateResult` of applying `g` (row layout, float32), with normalised `weights` per held update."""
        rows = self.held()
        n = self.count
        out = {k: t.clone() if self.dtype[k] == torch.float32 else t.to(self.dtype[k])
               for k, t in self.as_update(g).items()}
        g_sq = dict(zip(self.keys, self._norms([t for t in self.as_update(g).values()])))
        sqw = dict(g_sq)
        for i in range(n):
            if weights[i]:
                diff = self._norms(list(self.as_update(rows[i] - g).values()))
                for k, d in zip(self.keys, diff):
                    sqw[k] += weights[i] * d
        sqm = {k: sum(s[k] for s in self.sq) / n for k in self.keys}
        sim = self._similarity(g, g_sq) if self.similarity else {}
        return AggregateResult(update=out, similarity=sim, participants=tuple(self.ids),
                               weights=dict(zip(self.ids, map(float, weights))), key_sq_norm_weighted=sqw,
                               key_sq_norm_mean=sqm, info=info or {})

    def _similarity(self, g: torch.Tensor, g_sq: Mapping[str, float]) -> dict[str, float | None]:
        rows, n, sim = self.held(), self.count, {}
        for m, (s, e) in self.sim_slice.items():
            keys = [k for k in self.modules[m] if s <= self.key_slice[k][0] < e]
            g2 = sum(g_sq[k] for k in keys)
            if not keys or g2 <= 0:
                sim[m] = None             # ||G_m|| = 0: no direction to be similar to (ranks last)
                continue
            total = 0.0
            for i in range(n):
                f2 = sum(self.sq[i][k] for k in keys)
                if f2 > 0:
                    total += dot_sum64([g[s:e]], [rows[i, s:e]]) / math.sqrt(g2 * f2)
            sim[m] = total / n
        return sim


class CombinedAggregation(HeldUpdates):
    """Held updates combined at the end by `combine(held) -> (G in the row layout, normalised weights, info)`."""

    def __init__(self, combine: Callable[["CombinedAggregation"], tuple[torch.Tensor, Sequence[float], dict]],
                 modules, template, **kw):
        super().__init__(modules, template, **kw)
        self._combine = combine

    def finalize(self) -> AggregateResult:
        g, weights, info = self._combine(self)
        return self.result(g, weights, info)


def columnwise(rows: torch.Tensor, fn: Callable[[torch.Tensor], torch.Tensor], chunk: int = CHUNK) -> torch.Tensor:
    """fn applied to the rows' columns CHUNK at a time (fn: n x c -> c), so the work buffer is n x CHUNK."""
    out = torch.empty(rows.shape[1], dtype=torch.float32)
    for i in range(0, rows.shape[1], chunk):
        j = min(rows.shape[1], i + chunk)
        out[i:j] = fn(rows[:, i:j])
    return out
