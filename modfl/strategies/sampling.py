"""Client sampling per phase (`--clients-per-round m`), shared by fedavg, static and adaptive.

Each phase draws its m participants uniformly without replacement from the n clients, a fresh draw per phase seeded
by the run seed, the round and the phase's name, so a run (and its resume, on any transport) draws the same cohorts.
A client that sat out holds a stale model, so with sampling every phase sends its participants the whole current
global model and nothing is broadcast at a phase's end (the next phase's cohort downloads what it needs): the
standard FedAvg with client sampling. m = n (or no m) is exactly the run without sampling, bytes included.
docs/architecture.md, "Client sampling".
"""

from __future__ import annotations

import numpy as np

from modfl.core.params import Knob
from modfl.core.seeding import derive_seed
from modfl.core.strategy import StrategyContext
from modfl.errors import ConfigError


class ClientSampling:
    """Mixin for a Strategy: the `clients_per_round` knob and the phase's cohort."""

    clients_per_round = Knob(int, None, "clients sampled per phase, uniformly without replacement, a fresh draw each "
                             "phase seeded by the run seed, round and phase (default: every client)", min=1,
                             neutral=None)

    def check_sampling(self, ctx: StrategyContext) -> None:
        m = self.clients_per_round
        if m is not None and m > ctx.num_clients:
            raise ConfigError(f"--clients-per-round {m} exceeds the federation's {ctx.num_clients} clients; use at "
                              f"most {ctx.num_clients}")

    def cohort_size(self, ctx: StrategyContext) -> int:
        """m: the participants of every phase (n without sampling)."""
        m = self.clients_per_round
        return ctx.num_clients if m is None else min(m, ctx.num_clients)

    def sampling(self, ctx: StrategyContext) -> bool:
        return self.cohort_size(ctx) < ctx.num_clients

    def cohort(self, ctx: StrategyContext, r: int, phase: str) -> tuple[int, ...] | None:
        """The participants of round r's phase `phase` in id order; None (every client) without sampling."""
        if not self.sampling(ctx):
            return None
        rng = np.random.default_rng(derive_seed(ctx.seed, "sampling", r, phase))
        return tuple(sorted(int(c) for c in rng.choice(ctx.num_clients, size=self.cohort_size(ctx), replace=False)))
