"""User-level differential privacy, DP-FedAvg (docs/architecture.md, "Differential privacy").

Each client's uploaded update of a phase (every key it uploads) is clipped to L2 norm C; Gaussian noise of standard
deviation sigma = z C is added

- `central`: by the server, once, to the sum of the clipped updates: G = (sum_c clip(dw_c) + N(0, sigma^2 I)) / n,
  uniform weights (a sample-weighted sum would have sensitivity max_c a_c C). A phase that measures S_m releases the
  per-module sums of cosines sum_c cos(G_m, dw_c,m) too (each term in [-1, 1], so one client moves each sum by at most
  1 and the vector by at most sqrt(M)): they get N(0, (z sqrt(M))^2) each, a second Gaussian release of multiplier z.
  FedLAMA's moments are not released: both are reported as ||G_k||^2 (zero spread).
- `local`: by each client, to its own clipped update before it is encoded and uploaded: clip(dw_c) + N(0, sigma^2 I).
  Whatever the server computes from the noised uploads (the mean or a robust rule, S_m, moments) is post-processing.

Noise is drawn from generators seeded by (run seed, "dp-central", round, phase) and (run seed, "dp-local", round, phase,
client), key by key in the phase's key order, so a run, every transport and a resume draw the same noise.

The accountant is not here (core imports torch, numpy and safetensors only): the assembly hands the federation a
function `epsilon(noise_multiplier, releases, delta)` (modfl/privacy/accountant.py, Google's dp-accounting RDP).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import torch

from modfl.core.accumulator import AggregateResult, UpdateAccumulator, check_finite, check_update
from modfl.core.numerics import sq_norms64
from modfl.core.seeding import derive_seed
from modfl.errors import ConfigError

MODES = ("none", "central", "local")


@dataclass(frozen=True)
class PrivacySpec:
    """A run's `[privacy]` table, checked."""
    mode: str = "none"
    noise_multiplier: float = 1.0
    clip: float = 1.0
    delta: float = 1e-5
    target_epsilon: float | None = None

    @property
    def active(self) -> bool:
        return self.mode != "none"

    @staticmethod
    def from_table(table: Mapping[str, Any] | None) -> "PrivacySpec":
        t = dict(table or {})
        spec = PrivacySpec(mode=str(t.get("mode", "none")), noise_multiplier=float(t.get("noise_multiplier", 1.0)),
                           clip=float(t.get("clip", 1.0)), delta=float(t.get("delta", 1e-5)),
                           target_epsilon=None if t.get("target_epsilon") is None else float(t["target_epsilon"]))
        if spec.mode not in MODES:
            raise ConfigError(f"--dp {spec.mode!r}: give central (the server adds the noise) or local (each client "
                              "does, before upload), or none")
        if spec.active and not (spec.noise_multiplier > 0 and spec.clip > 0 and 0 < spec.delta < 1):
            raise ConfigError("--dp needs --noise-multiplier z > 0, --clip C > 0 and 0 < --delta < 1 "
                              f"(got z={spec.noise_multiplier:g}, C={spec.clip:g}, delta={spec.delta:g})")
        if spec.target_epsilon is not None and not (spec.active and spec.target_epsilon > 0):
            raise ConfigError("--target-epsilon needs --dp central or local and a value > 0")
        return spec

    def releases(self, uploads: bool, similarity: bool) -> int:
        """Gaussian releases (of multiplier z) a phase makes: the update, and under central DP the S_m sums."""
        if not self.active or not uploads:
            return 0
        return 1 + (self.mode == "central" and similarity)


def clip_whole(update: Mapping[str, torch.Tensor], keys: Sequence[str], bound: float,
               sq: Mapping[str, float] | None = None) -> tuple[dict[str, torch.Tensor], bool]:
    """(the update scaled to norm <= bound over all `keys`, whether it was scaled); the factor in float64."""
    sq = sq if sq is not None else dict(zip(keys, sq_norms64([update[k] for k in keys])))
    norm = math.sqrt(sum(sq[k] for k in keys))
    if norm <= bound:
        return dict(update), False
    f = bound / norm
    return {k: (update[k] * f if k in sq else update[k]) for k in update}, True


def add_noise(tensors: Mapping[str, torch.Tensor], keys: Sequence[str], std: float, seed: int) -> None:
    """tensors[k] += N(0, std^2), in place, drawn key by key in `keys` order from one generator seeded by `seed`."""
    g = torch.Generator().manual_seed(seed)
    for k in keys:
        t = tensors[k]
        t.add_(torch.randn(t.shape, generator=g, dtype=torch.float32).to(t.dtype), alpha=std)


class CentralDP:
    """Central DP-FedAvg over one phase: clip each update, sum (uniform mean), add the noise, release S_m noised."""

    def __init__(self, spec: PrivacySpec, seed: int, modules, template, *, similarity: bool, similarity_keys):
        self.spec, self.seed = spec, seed
        self.inner = UpdateAccumulator(modules, template, similarity=similarity, weighting="uniform",
                                       similarity_keys=similarity_keys)
        self.keys = self.inner.keys
        self._shape = {k: tuple(template[k].shape) for k in self.keys}
        self._dtype = {k: template[k].dtype for k in self.keys}
        self.clipped: list[int] = []

    def add(self, client_id: int, num_samples: int, update: Mapping[str, torch.Tensor]) -> None:
        check_update(client_id, num_samples, update, self.keys, self._shape, self._dtype)
        sq = dict(zip(self.keys, sq_norms64([update[k] for k in self.keys])))
        check_finite(client_id, self.keys, sq)
        upd, was = clip_whole(update, self.keys, self.spec.clip, sq)
        self.inner.add(client_id, num_samples, upd)
        if was:
            self.clipped.append(client_id)

    def finalize(self) -> AggregateResult:
        n = self.inner.count
        sigma = self.spec.noise_multiplier * self.spec.clip
        res = self.inner.finalize(perturb=lambda g: add_noise(g, self.keys, sigma / n, self.seed))
        g = torch.Generator().manual_seed(derive_seed(self.seed, "similarity"))
        m = len(res.similarity)
        for mod in sorted(res.similarity):
            s = res.similarity[mod]
            noise = float(torch.randn((), generator=g, dtype=torch.float64)) * self.spec.noise_multiplier * math.sqrt(m)
            res.similarity[mod] = None if s is None else max(-1.0, min(1.0, s + noise / n))
        g2 = dict(zip(self.keys, sq_norms64([res.update[k] for k in self.keys])))
        res.key_sq_norm_weighted = dict(g2)          # no spread is released: FedLAMA sees zero discrepancy
        res.key_sq_norm_mean = dict(g2)
        res.info = {"dp": "central", "clipped": list(self.clipped), "sigma": sigma}
        return res


class LocalNoise:
    """A client's local DP: clip its whole upload to C and add N(0, (z C)^2) before encoding."""

    def __init__(self, spec: PrivacySpec):
        self.spec = spec

    def privatize(self, update: Mapping[str, torch.Tensor], keys: Sequence[str], seed: int) -> dict:
        upd, _ = clip_whole(update, keys, self.spec.clip)
        upd = {k: v.clone() if v is update.get(k) else v for k, v in upd.items()}
        add_noise(upd, keys, self.spec.noise_multiplier * self.spec.clip, seed)
        return upd


def local_noise(config: Mapping[str, Any]) -> LocalNoise | None:
    """The client side of a run's `[privacy]` table (None unless --dp local)."""
    spec = PrivacySpec.from_table(config.get("privacy"))
    return LocalNoise(spec) if spec.mode == "local" else None


@dataclass(frozen=True)
class Privacy:
    """What the federation needs: the spec and the accountant, epsilon(noise_multiplier, releases, delta)."""
    spec: PrivacySpec
    epsilon: Callable[[float, int, float], float]

    def epsilon_after(self, releases: int) -> float:
        return self.epsilon(self.spec.noise_multiplier, releases, self.spec.delta) if releases else 0.0
