"""The UpdateAccumulator as it was before issue 11 (float32 norms and BLAS dots), kept for bench_aggregation.py only.

It measures the cost of the float64-accurate reductions against this baseline in the same run. Not used by modfl.
The text below is the original module docstring.

Streaming aggregation of client updates with module-wise cosine similarity (DESIGN §4).

For each module m the accumulator keeps two model-sized running sums, whatever the number of clients:

    A_m = sum_c  a_c * dw_{c,m}                 (a_c = client weight: sample count, or 1 for an unweighted mean)
    U_m = sum_c  dw_{c,m} / ||dw_{c,m}||        (a zero-norm update contributes 0)

At the end the global update is G_m = A_m / sum_c a_c, and the paper's similarity

    S_m = (1/n) sum_c cos(G_m, dw_{c,m}) = (G_m . U_m) / (n ||G_m||)

needs no second pass over the clients. When ||G_m|| = 0 the cosine is undefined; S_m is reported as 0.0 then (the
module did not move on aggregate, the least "slow-converging" signal there is). n counts every participant, including
those whose update for m is exactly zero.

Updates must be added in ascending client-id order: floating-point sums are not associative, so a fixed order is what
makes the result bitwise independent of arrival order. The accumulator enforces it.

Besides, per key it keeps two scalars, sum_c a_c ||dw_{c,k}||^2 and sum_c ||dw_{c,k}||^2, so strategies such as FedLAMA
can derive the weighted spread of the clients around the mean (sum_c p_c ||w_c - w_bar||^2 = sum_c p_c ||dw_c||^2 - ||G||^2)
without holding the updates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import torch

from modfl.errors import UserError


#: updates folded into the sums per pass, and the slice length of that pass (256 KiB of float32 per update)
BLOCK = 8
CHUNK = 1 << 16


class UpdateRejected(UserError):
    """A client update does not match what the phase asked for (keys, shapes, dtype, finiteness)."""


@dataclass
class AggregateResult:
    update: dict[str, torch.Tensor]           # G per key (the weighted mean update)
    similarity: dict[str, float]              # S_m per module (only when requested)
    participants: tuple[int, ...]
    weights: dict[int, float]                 # normalised k_c
    key_sq_norm_weighted: dict[str, float] = field(default_factory=dict)   # sum_c k_c ||dw_{c,k}||^2 (normalised k_c)
    key_sq_norm_mean: dict[str, float] = field(default_factory=dict)       # (1/n) sum_c ||dw_{c,k}||^2


class UpdateAccumulator:
    """Accumulates client updates for a fixed set of keys grouped into modules.

    `modules` maps module name -> ordered keys; `template` gives each key's shape and dtype (the global model's tensors).
    """

    def __init__(self, modules: Mapping[str, Sequence[str]], template: Mapping[str, torch.Tensor],
                 similarity: bool = True, weighting: str = "samples", acc_dtype: torch.dtype = torch.float32):
        if weighting not in ("samples", "uniform"):
            raise ValueError(f"weighting must be 'samples' or 'uniform', not {weighting!r}")
        self.modules = {m: list(ks) for m, ks in modules.items() if ks}
        self.keys = [k for ks in self.modules.values() for k in ks]
        self.similarity = similarity
        self.weighting = weighting
        self._shape = {k: tuple(template[k].shape) for k in self.keys}
        self._dtype = {k: template[k].dtype for k in self.keys}
        self._acc = {k: torch.zeros(self._shape[k], dtype=acc_dtype) for k in self.keys}
        self._unit = {k: torch.zeros(self._shape[k], dtype=acc_dtype) for k in self.keys} if similarity else {}
        self._sqw = {k: 0.0 for k in self.keys}
        self._sq = {k: 0.0 for k in self.keys}
        self._weights: dict[int, float] = {}
        self._pending: list[tuple[float, dict[str, float], Mapping[str, torch.Tensor]]] = []
        self._acc_dtype = acc_dtype
        self._last_id = -1
        self._done = False

    # -- accounting helpers (used by tests and benchmarks) -------------------------------------------------------
    def buffers(self) -> list[torch.Tensor]:
        """The model-sized buffers this accumulator owns (constant in the number of clients)."""
        return list(self._acc.values()) + list(self._unit.values())

    @property
    def pending(self) -> int:
        """Updates held until the next block flush (at most BLOCK, whatever the number of clients)."""
        return len(self._pending)

    @property
    def count(self) -> int:
        return len(self._weights)

    # -- streaming -----------------------------------------------------------------------------------------------------
    def add(self, client_id: int, num_samples: int, update: Mapping[str, torch.Tensor]) -> None:
        """Validate one update now; fold it into the sums with the next block (BLOCK updates per pass)."""
        if self._done:
            raise RuntimeError("accumulator already finalised")
        if client_id <= self._last_id:
            raise RuntimeError(f"updates must arrive in ascending client id order (got {client_id} after {self._last_id})")
        self._check(client_id, num_samples, update)
        a = float(num_samples) if self.weighting == "samples" else 1.0
        # one pass per tensor gives its norm, which doubles as the finiteness check (a NaN/Inf anywhere, or a
        # magnitude so large that the squares overflow, makes the norm non-finite); it runs before anything is
        # accumulated, so a rejected update leaves the sums untouched
        norms = torch.stack(torch._foreach_norm([update[k] for k in self.keys])).tolist() if self.keys else []
        sq: dict[str, float] = {}
        for k, nk in zip(self.keys, norms):
            if not math.isfinite(nk):
                raise UpdateRejected(f"client {client_id}: tensor {k} contains NaN/Inf or values too large to average")
            sq[k] = nk * nk
        inv = {}
        for mod, ks in self.modules.items():
            for k in ks:
                self._sqw[k] += a * sq[k]
                self._sq[k] += sq[k]
            norm = math.sqrt(sum(sq[k] for k in ks))
            inv[mod] = 1.0 / norm if norm > 0 else 0.0
        self._pending.append((a, inv, update))
        self._weights[client_id] = a
        self._last_id = client_id
        if len(self._pending) == BLOCK:
            self._flush()

    def _flush(self) -> None:
        """Fold the pending updates into A and U in one pass over the accumulators.

        The pass walks the accumulators in cache-sized slices; within a slice every pending update is added to A and
        then, while its slice is still in cache, to U. So A and U are read and written once per block instead of once
        per client, and each update is read from memory once: traffic per client drops from ~7 to ~2 + 4/BLOCK model
        sizes (the norm pass, the update read, A and U amortised). Clients are still added in client-id order, so the
        result is deterministic and, per element, the same sequence of float additions as the one-by-one form.
        """
        if not self._pending:
            return
        for mod, ks in self.modules.items():
            coefs = [(a, inv[mod] if self.similarity else 0.0, u) for a, inv, u in self._pending]
            for k in ks:
                acc = self._acc[k].view(-1)
                unit = self._unit[k].view(-1) if self.similarity else None
                flat = [(a, s, u[k].reshape(-1)) for a, s, u in coefs]
                n = acc.numel()
                for i in range(0, n, CHUNK):
                    j = min(n, i + CHUNK)
                    a_ij = acc[i:j]
                    u_ij = unit[i:j] if unit is not None else None
                    for a, s, f in flat:
                        d = f[i:j]                         # read from memory once, then hit in cache for U
                        a_ij.add_(d, alpha=a)
                        if s:
                            u_ij.add_(d, alpha=s)
        self._pending.clear()

    def _check(self, cid: int, num_samples: int, update: Mapping[str, torch.Tensor]) -> None:
        if not isinstance(num_samples, int) or num_samples <= 0:
            raise UpdateRejected(f"client {cid}: sample count must be a positive integer, got {num_samples!r}")
        missing = [k for k in self.keys if k not in update]
        extra = [k for k in update if k not in self._shape]
        if missing or extra:
            raise UpdateRejected(
                f"client {cid}: update keys do not match the phase (missing {missing[:3]}, unexpected {extra[:3]})")
        for k in self.keys:
            t = update[k]
            if tuple(t.shape) != self._shape[k]:
                raise UpdateRejected(f"client {cid}: tensor {k} has shape {tuple(t.shape)}, expected {self._shape[k]}")
            if t.dtype != self._dtype[k]:
                raise UpdateRejected(f"client {cid}: tensor {k} has dtype {t.dtype}, expected {self._dtype[k]}")

    def finalize(self) -> AggregateResult:
        if not self._weights:
            raise RuntimeError("no client updates were added")
        self._flush()
        self._done = True
        total = sum(self._weights.values())
        n = len(self._weights)
        update: dict[str, torch.Tensor] = {}
        for k, a in self._acc.items():
            a.div_(total)                      # in place: A_m becomes G_m, no extra buffer
            update[k] = a if a.dtype == self._dtype[k] else a.to(self._dtype[k])
        sim: dict[str, float] = {}
        if self.similarity:
            for mod, ks in self.modules.items():
                dot = sum(_dot64(self._acc[k], self._unit[k]) for k in ks)
                gnorm = math.sqrt(sum(_dot64(self._acc[k], self._acc[k]) for k in ks))
                sim[mod] = dot / (n * gnorm) if gnorm > 0 else 0.0
            self._unit = {}                    # release the second buffer as soon as S_m is known
        weights = {c: w / total for c, w in self._weights.items()}
        return AggregateResult(
            update=update, similarity=sim, participants=tuple(sorted(self._weights)), weights=weights,
            key_sq_norm_weighted={k: v / total for k, v in self._sqw.items()},
            key_sq_norm_mean={k: v / n for k, v in self._sq.items()},
        )


def _dot64(a: torch.Tensor, b: torch.Tensor) -> float:
    """a . b as a Python float (BLAS dot over the flat tensors; the sums across tensors are taken in float64)."""
    return float(torch.dot(a.reshape(-1), b.reshape(-1)))


def similarity_by_definition(updates: Sequence[Mapping[str, torch.Tensor]], weights: Sequence[float],
                             modules: Mapping[str, Sequence[str]]) -> dict[str, float]:
    """The paper's S_m computed literally (holds all updates; for tests and as the reference)."""
    total = float(sum(weights))
    out = {}
    for mod, ks in modules.items():
        flat = [torch.cat([u[k].reshape(-1).double() for k in ks]) for u in updates]
        g = sum((w / total) * f for w, f in zip(weights, flat))
        cs = []
        for f in flat:
            denom = float(g.norm() * f.norm())
            cs.append(float(g @ f) / denom if denom > 0 else 0.0)
        out[mod] = sum(cs) / len(cs)
    return out
