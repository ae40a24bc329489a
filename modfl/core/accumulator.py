"""Streaming aggregation of client updates with module-wise cosine similarity (docs/architecture.md, "The math").

For each module m the accumulator keeps two model-sized running sums, whatever the number of clients:

    A_m = sum_c  a_c * dw_{c,m}                 (a_c = client weight: sample count, or 1 for an unweighted mean)
    U_m = sum_c  dw_{c,m} / ||dw_{c,m}||        (a zero-norm update contributes 0)

At the end the global update is G_m = A_m / sum_c a_c, and the paper's similarity

    S_m = (1/n) sum_c cos(G_m, dw_{c,m}) = (G_m . U_m) / (n ||G_m||)

needs no second pass over the clients. n counts every participant, including those whose update for m is exactly zero
(their cosine is taken as 0).

Which tensors count for S_m: `similarity_keys` (default: all). The federation passes the model's parameters, so S_m
measures what gradient descent moved; floating-point buffers (BatchNorm running statistics) travel, are averaged and
counted as bytes, but their changes are large and nearly the same on every client and would swamp the signal
(docs/architecture.md, "The math").

When ||G_m|| = 0 (or the module has no tensor that counts) the cosine is undefined and S_m is None: the module did not
move on aggregate, so it is not slow-converging, and selections rank it after every module with a defined S_m
(`modfl.strategies.adaptive.top_zeta`).

Precision: A and U are float32 (model-sized); every norm and dot product is reduced to float64 accuracy by
`modfl.core.numerics` (float32 row partials summed in float64), because a float32 norm over a million elements is off
by ~1e-4 relative.

Updates must be added in ascending client-id order: floating-point sums are not associative, so a fixed order is what
makes the result bitwise independent of arrival order. The accumulator enforces it.

Besides, per key it keeps two scalars, sum_c a_c ||dw_{c,k}||^2 and sum_c ||dw_{c,k}||^2 (float64, from float64-accurate
norms), so strategies such as FedLAMA can derive the weighted spread of the clients around the mean
(sum_c p_c ||w_c - w_bar||^2 = sum_c p_c ||dw_c||^2 - ||G||^2) without holding the updates. The subtraction cancels when
the spread is small, so both terms must be accurate well below the relative spread: with float64-accurate squared norms
(~5e-8) and ||G||^2 from the float32 mean (its rounding errors are independent per element, ~1e-10 relative on a
1 M-element tensor), the spread is good to ~1e-5 relative at a relative spread of 1e-4, where float32 norms gave 26 %.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Collection, Mapping, Sequence

import torch

from modfl.core.numerics import SqNorms, dot_sum64, reduced_whole
from modfl.errors import UserError


#: the largest squared norm accepted: float32 sums of squares (and the float32 accumulators) must not overflow
_SQ_MAX = float(torch.finfo(torch.float32).max)

#: updates folded into the sums per pass, and the slice length of that pass (256 KiB of float32 per update)
BLOCK = 8
CHUNK = 1 << 16


def similarity_keys(param_keys: Collection[str], buffers: bool = False) -> frozenset[str] | None:
    """The keys S_m is taken over, for `UpdateAccumulator(similarity_keys=...)`: the model's parameters, or every
    travelling key (None) when a phase asks for its floating-point buffers too (`Phase.similarity_buffers`).

    The one place the rule lives, so the federation and the strategy kit's driver measure the same S_m
    (docs/architecture.md, "The math": buffers' changes are large and alike on every client and would swamp the signal).
    """
    return None if buffers else frozenset(param_keys)


class UpdateRejected(UserError):
    """A client update does not match what the phase asked for (keys, shapes, dtype, finiteness)."""


def check_update(cid: int, num_samples: int, update: Mapping[str, torch.Tensor], keys: Sequence[str],
                 shapes: Mapping[str, tuple], dtypes: Mapping[str, torch.dtype]) -> None:
    """Refuse an update whose sample count, keys, shapes or dtypes are not the phase's (every aggregation rule
    checks its input through this one function, before the rule sees it)."""
    if not isinstance(num_samples, int) or num_samples <= 0:
        raise UpdateRejected(f"client {cid}: sample count must be a positive integer, got {num_samples!r}")
    missing = [k for k in keys if k not in update]
    extra = [k for k in update if k not in shapes]
    if missing or extra:
        raise UpdateRejected(
            f"client {cid}: update keys do not match the phase (missing {missing[:3]}, unexpected {extra[:3]})")
    for k in keys:
        t = update[k]
        if tuple(t.shape) != shapes[k]:
            raise UpdateRejected(f"client {cid}: tensor {k} has shape {tuple(t.shape)}, expected {shapes[k]}")
        if t.dtype != dtypes[k]:
            raise UpdateRejected(f"client {cid}: tensor {k} has dtype {t.dtype}, expected {dtypes[k]}")


def check_finite(cid: int, keys: Sequence[str], sq: Mapping[str, float]) -> None:
    """Refuse an update with a NaN/Inf (or values whose squares overflow float32) from its per-key squared norms."""
    for k in keys:
        if not sq[k] <= _SQ_MAX:
            raise UpdateRejected(f"client {cid}: tensor {k} contains NaN/Inf or values too large to average")


@dataclass
class AggregateResult:
    update: dict[str, torch.Tensor]           # G per key (the weighted mean update)
    similarity: dict[str, float | None]       # S_m per module (only when requested); None = undefined (||G_m|| = 0)
    participants: tuple[int, ...]
    weights: dict[int, float]                 # normalised k_c
    key_sq_norm_weighted: dict[str, float] = field(default_factory=dict)   # sum_c k_c ||dw_{c,k}||^2 (normalised k_c)
    key_sq_norm_mean: dict[str, float] = field(default_factory=dict)       # (1/n) sum_c ||dw_{c,k}||^2
    #: what a rule other than the mean reports about the phase (clipped / selected clients, its bound), for the
    #: phase's metrics line; empty for the mean
    info: dict = field(default_factory=dict)


class UpdateAccumulator:
    """Accumulates client updates for a fixed set of keys grouped into modules.

    `modules` maps module name -> ordered keys; `template` gives each key's shape and dtype (the global model's tensors).
    `similarity_keys`: the keys that count for S_m (None = every key); all keys are averaged either way.
    """

    def __init__(self, modules: Mapping[str, Sequence[str]], template: Mapping[str, torch.Tensor],
                 similarity: bool = True, weighting: str = "samples", acc_dtype: torch.dtype = torch.float32,
                 similarity_keys: Collection[str] | None = None):
        if weighting not in ("samples", "uniform"):
            raise ValueError(f"weighting must be 'samples' or 'uniform', not {weighting!r}")
        self.modules = {m: list(ks) for m, ks in modules.items() if ks}
        self.keys = [k for ks in self.modules.values() for k in ks]
        self.similarity = similarity
        self.weighting = weighting
        counted = set(self.keys) if similarity_keys is None else set(similarity_keys)
        # per module, the keys S_m is taken over (in module order); U is kept for these only
        self.sim_modules = {m: [k for k in ks if k in counted] for m, ks in self.modules.items()}
        self._sim_keys = {k for ks in self.sim_modules.values() for k in ks}
        self._shape = {k: tuple(template[k].shape) for k in self.keys}
        self._dtype = {k: template[k].dtype for k in self.keys}
        # Small keys (those `SqNorms` reduces whole: models have hundreds of them, biases, norms, small convs) live in
        # one flat A and one flat U, ordered by module and, within a module, S_m's keys first, so that each module's
        # share is one slice. The norm pass already gathers an update's small tensors into one vector; folding that
        # vector costs one call per update (and one per module for U) instead of one per key, which on the `paper`
        # preset's 198 small tensors was most of the cost of the float64-accurate norms (docs/BENCHMARKS.md). Per
        # element the additions are the same, in the same client order, as key by key.
        numel = {k: math.prod(self._shape[k]) for k in self.keys}
        self._flat_keys = [k for m, ks in self.modules.items() for sim_first in (True, False) for k in ks
                           if reduced_whole(numel[k]) and (k in self._sim_keys) == sim_first]
        self._large = {m: [k for k in ks if not reduced_whole(numel[k])] for m, ks in self.modules.items()}
        self._norm_keys = self._flat_keys + [k for ks in self._large.values() for k in ks]
        self._norms = SqNorms([numel[k] for k in self._norm_keys])     # float64-accurate, planned once
        assert self._norms.small == list(range(len(self._flat_keys)))  # the gather's head is the flat layout
        self._flat_numel = [numel[k] for k in self._flat_keys]
        self._flat_sim: dict[str, tuple[int, int]] = {}                # module -> its S_m keys' slice of the flat U
        pos = 0
        for m, ks in self.modules.items():
            n_sim = sum(numel[k] for k in ks if reduced_whole(numel[k]) and k in self._sim_keys)
            self._flat_sim[m] = (pos, pos + n_sim)
            pos += sum(numel[k] for k in ks if reduced_whole(numel[k]))
        n_flat = sum(self._flat_numel)
        self._flat_acc = torch.zeros(n_flat, dtype=acc_dtype) if self._flat_keys else None
        n_flat_sim = max((e for _, e in self._flat_sim.values()), default=0)
        self._flat_unit = torch.zeros(n_flat, dtype=acc_dtype) if similarity and n_flat_sim else None
        self._acc = {k: torch.zeros(self._shape[k], dtype=acc_dtype) for ks in self._large.values() for k in ks}
        self._unit = {k: torch.zeros(self._shape[k], dtype=acc_dtype) for ks in self._large.values() for k in ks
                      if k in self._sim_keys} if similarity else {}
        self._sqw = {k: 0.0 for k in self.keys}
        self._sq = {k: 0.0 for k in self.keys}
        self._weights: dict[int, float] = {}
        # (weight, 1/||dw_m|| per module, the update, its small tensors as one flat vector)
        self._pending: list[tuple[float, dict[str, float], Mapping[str, torch.Tensor], torch.Tensor | None]] = []
        self._acc_dtype = acc_dtype
        self._last_id = -1
        self._done = False

    # -- accounting helpers (used by tests and benchmarks) -------------------------------------------------------
    def buffers(self) -> list[torch.Tensor]:
        """The model-sized buffers this accumulator owns (constant in the number of clients)."""
        flat = [t for t in (self._flat_acc, self._flat_unit) if t is not None]
        return flat + list(self._acc.values()) + list(self._unit.values())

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
        # one pass per tensor gives its squared norm, which doubles as the finiteness check (a NaN/Inf anywhere, or a
        # magnitude so large that the squares overflow float32, makes it non-finite or too large); it runs before
        # anything is accumulated, so a rejected update leaves the sums untouched
        sqs, small = self._norms.with_small([update[k] for k in self._norm_keys])
        sq = dict(zip(self._norm_keys, sqs))
        check_finite(client_id, self.keys, sq)
        for k in self.keys:
            self._sqw[k] += a * sq[k]
            self._sq[k] += sq[k]
        inv = {}
        for mod, ks in self.sim_modules.items():
            norm = math.sqrt(sum(sq[k] for k in ks))
            inv[mod] = 1.0 / norm if norm > 0 else 0.0
        self._pending.append((a, inv, update, small))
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
        The small keys are cache-sized as a whole: their flat vector is added with one call per update (A) and one
        per update and module (U).
        """
        if not self._pending:
            return
        if self._flat_acc is not None:
            sim_slices = [(m, s, e) for m, (s, e) in self._flat_sim.items() if e > s] if self._flat_unit is not None \
                else []
            for a, inv, _, small in self._pending:
                self._flat_acc.add_(small, alpha=a)
                for m, s, e in sim_slices:
                    if inv[m]:
                        self._flat_unit[s:e].add_(small[s:e], alpha=inv[m])
        for mod in self.modules:
            for k in self._large[mod]:
                acc = self._acc[k].view(-1)
                unit = self._unit[k].view(-1) if k in self._unit else None
                flat = [(a, inv[mod] if unit is not None else 0.0, u[k].reshape(-1)) for a, inv, u, _ in self._pending]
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
        check_update(cid, num_samples, update, self.keys, self._shape, self._dtype)

    def finalize(self, perturb: Callable[[dict[str, torch.Tensor]], None] | None = None) -> AggregateResult:
        """G, and S_m against G. `perturb(G)` (central DP's noise, core/privacy.py) may change the float32 mean in
        place before anything is derived from it, so S_m is measured against the change that is released."""
        if not self._weights:
            raise RuntimeError("no client updates were added")
        self._flush()
        self._done = True
        total = sum(self._weights.values())
        n = len(self._weights)
        if self._flat_acc is not None:
            # back to one tensor per key; clones, so that no two results share storage (safetensors refuses those)
            self._flat_acc.div_(total)
            parts = self._flat_acc.split(self._flat_numel)
            self._acc.update({k: p.view(self._shape[k]).clone() for k, p in zip(self._flat_keys, parts)})
            if self._flat_unit is not None:
                parts = self._flat_unit.split(self._flat_numel)
                self._unit.update({k: p.view(self._shape[k]) for k, p in zip(self._flat_keys, parts)
                                   if k in self._sim_keys})
            self._flat_acc = self._flat_unit = None
        update: dict[str, torch.Tensor] = {}
        flat_keys = set(self._flat_keys)
        for k in self.keys:
            a = self._acc[k]
            if k not in flat_keys:
                a.div_(total)                  # in place: A_m becomes G_m, no extra buffer
            update[k] = a if a.dtype == self._dtype[k] else a.to(self._dtype[k])
        if perturb is not None:
            perturb(self._acc)
            update = {k: self._acc[k] if self._acc[k].dtype == self._dtype[k] else self._acc[k].to(self._dtype[k])
                      for k in self.keys}
        sim: dict[str, float | None] = {}
        if self.similarity:
            gsq = dict(zip(self._norm_keys, self._norms([self._acc[k] for k in self._norm_keys])))
            for mod, ks in self.sim_modules.items():
                g2 = sum(gsq[k] for k in ks)
                dot = dot_sum64([self._acc[k] for k in ks], [self._unit[k] for k in ks])
                # ||G_m|| = 0: no direction to be similar to; None ranks last (module docstring)
                sim[mod] = dot / (n * math.sqrt(g2)) if g2 > 0 else None
            self._unit = {}                    # release the second buffer as soon as S_m is known
        weights = {c: w / total for c, w in self._weights.items()}
        return AggregateResult(
            update=update, similarity=sim, participants=tuple(sorted(self._weights)), weights=weights,
            key_sq_norm_weighted={k: v / total for k, v in self._sqw.items()},
            key_sq_norm_mean={k: v / n for k, v in self._sq.items()},
        )


def similarity_by_definition(updates: Sequence[Mapping[str, torch.Tensor]], weights: Sequence[float],
                             modules: Mapping[str, Sequence[str]]) -> dict[str, float | None]:
    """The paper's S_m computed literally in float64 (holds all updates; for tests); None where ||G_m|| = 0."""
    total = float(sum(weights))
    out = {}
    for mod, ks in modules.items():
        flat = [torch.cat([u[k].reshape(-1).double() for k in ks]) for u in updates]
        g = sum((w / total) * f for w, f in zip(weights, flat))
        if float(g.norm()) == 0.0:
            out[mod] = None
            continue
        cs = []
        for f in flat:
            denom = float(g.norm() * f.norm())
            cs.append(float(g @ f) / denom if denom > 0 else 0.0)
        out[mod] = sum(cs) / len(cs)
    return out
