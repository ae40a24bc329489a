"""StrategyDriver: runs a strategy's rounds against synthetic client updates - no model, no training, no transport.

The federation loop is mirrored where it matters to a strategy: the same key selection per phase, the same byte
counting (download and broadcast per participant, upload per participant), the real `UpdateAccumulator` for the
aggregate, S_m and the per-key norms. Only the client updates are synthetic. They are drawn per (seed, round, phase,
client) and shaped so adaptive strategies have something to decide on: each module has its own update scale, its own
decay rate over rounds and its own trend of agreement between clients (so S_m, update norms and their rankings change
between modules and rounds), with per-round jitter.

The driver also tracks which version of every tensor the server and each client hold, to find updates computed from a
stale base (see `strict_sync`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Collection, Mapping

import numpy as np
import torch

from modfl.core.accumulator import UpdateAccumulator, similarity_keys
from modfl.core.partition import ModulePartition, parameter_keys
from modfl.core.plan import PhaseError, PhasePlan, plan_phase
from modfl.core.seeding import derive_seed
from modfl.core.strategy import Phase, PhaseResult, Strategy, StrategyContext
from modfl.testing.harness import context_from_state
from modfl.testing.violation import Findings, short



@dataclass(frozen=True)
class PhaseRecord:
    round: int
    index: int
    phase: Phase
    bytes_up: int
    bytes_down: int


class StrategyDriver:
    """Drives one strategy instance through rounds; problems found go to `findings`.

    strict_sync: clients must hold exactly the server's current version of every tensor they upload an update for
    (they received it and trained only from it). Turn it off for strategies whose clients deliberately keep local,
    un-synced copies (FedLAMA-style intervals, personalised layers).

    param_keys: the model's parameter keys, so that S_m covers what the federation's covers (the parameters, or every
    travelling key for a phase with `similarity_buffers`; one rule, `modfl.core.accumulator.similarity_keys`). A state
    dict cannot tell parameters from buffers, so without it every key counts as a parameter; `for_model` passes it.
    """

    @classmethod
    def for_model(cls, model: torch.nn.Module, **kw) -> "StrategyDriver":
        """A driver over a model's partition, state dict and parameter keys (what the federation reads from it)."""
        return cls(model.partition(), model.state_dict(), param_keys=parameter_keys(model), **kw)

    def __init__(self, partition: ModulePartition, state: Mapping[str, torch.Tensor], num_clients: int = 4,
                 rounds: int = 4, local_epochs: int = 1, seed: int = 0,
                 client_samples: Mapping[int, int] | None = None, strict_sync: bool = True, max_phases: int = 8,
                 findings: Findings | None = None, param_keys: Collection[str] | None = None):
        self.ctx: StrategyContext = context_from_state(partition, state, num_clients, rounds, local_epochs,
                                                       client_samples, seed)
        self.partition = partition
        self.template = {k: state[k] for k in self.ctx.key_module}
        self.param_keys = frozenset(param_keys) if param_keys is not None else frozenset(self.template)
        self.seed = seed
        self.strict_sync = strict_sync
        self.max_phases = max_phases
        self.findings = findings if findings is not None else Findings("strategy contract")
        self.total_bytes = 0
        self._module_keys = {m: [k for k in self.template if self.ctx.key_module[k] == m] for m in partition.names}
        rng = np.random.default_rng(derive_seed(seed, "driver-profile"))
        n = len(partition.names)
        self._scale = dict(zip(partition.names, 10.0 ** rng.uniform(-3, -1, n)))
        self._decay = dict(zip(partition.names, rng.uniform(0.55, 0.97, n)))
        # agreement between clients follows a logistic trend per module, so modules overtake each other over rounds
        # and a strategy's history (cumulative scores, references) matters to its next decision
        self._agree_logit = dict(zip(partition.names, rng.uniform(-2.0, 2.0, n)))
        self._agree_slope = dict(zip(partition.names, rng.uniform(-1.0, 1.0, n)))
        # version bookkeeping: the server's version of each key; each client's (None = no server copy / changed locally)
        self._next_version = 1
        self._stale_phases = 0
        self._server = {k: 0 for k in self.template}
        self._client: dict[int, dict[str, int | None]] = {c: {k: None for k in self.template}
                                                          for c in range(num_clients)}

    # -- phases -------------------------------------------------------------------------------------------------------
    def run(self, strategy: Strategy, rounds: range | None = None) -> list[PhaseRecord]:
        records: list[PhaseRecord] = []
        for r in rounds if rounds is not None else range(self.ctx.rounds):
            got = self.run_round(strategy, r)
            if got is None:
                break
            records.extend(got)
        return records

    def run_round(self, strategy: Strategy, r: int) -> list[PhaseRecord] | None:
        """The records of round r, or None when a phase was too broken to go on (the findings say why)."""
        f = self.findings
        records = []
        phase = strategy.begin_round(r)
        where = f"begin_round({r})"
        pi = 0
        while phase is not None:
            if pi >= self.max_phases:
                f.add(f"round {r} did not end after {self.max_phases} phases; end_phase must return None to close "
                      "the round")
                return None
            resolved = self._resolve(phase, where)
            if resolved is None:
                return None
            rec, result = self._simulate(r, pi, phase, *resolved[1:], plan=resolved[0])
            records.append(rec)
            where = f"end_phase({r}, {phase.name!r})"
            phase = strategy.end_phase(r, phase, result)
            pi += 1
        return records

    def _resolve(self, phase, where: str):
        """The phase's plan (the loop's own `plan_phase`), its problems turned into findings; None when fatal."""
        try:
            plan = plan_phase(self.ctx, phase, where)
        except PhaseError as e:
            for p in e.problems:
                self.findings.add(p)
            return None
        for w in plan.warnings:
            self.findings.add(w)
        keys = {"train": plan.train if plan.train is not None else
                tuple(k for k, m in self.ctx.key_module.items() if m in set(plan.trained)),
                "upload": plan.upload, "download": plan.download, "broadcast_after": plan.broadcast}
        return plan, plan.clients, keys, set(plan.trained)

    def _simulate(self, r: int, pi: int, phase: Phase, clients, keys, trained,
                  plan: PhasePlan) -> tuple[PhaseRecord, PhaseResult]:
        f = self.findings
        down, up, bc = keys["download"], keys["upload"], keys["broadcast_after"]
        for c in clients:
            for k in down:
                self._client[c][k] = self._server[k]
        # an engine that uploads tensor values (the server subtracts its own copy) has no client-side base to check
        if self.strict_sync and up and not getattr(phase, "upload_values", False):
            stale_mods = [m for m in self.partition.names
                          if any(self.ctx.key_module[k] == m and self._client[c][k] != self._server[k]
                                 for c in clients for k in up)]
            stale_clients = sorted({c for c in clients for k in up if self._client[c][k] != self._server[k]})
            if stale_mods:
                self._stale_phases += 1
                if self._stale_phases <= 3:
                    f.add(f"round {r} phase {phase.name!r}: client(s) {short(stale_clients)} upload updates of "
                          f"module(s) {', '.join(stale_mods)} computed from copies that are not the server's current "
                          "ones (never received, or changed locally since), so the server would add them to a "
                          "different base; send them down first (download, or the previous phase's broadcast_after), "
                          "or pass strict_sync=False if clients keep local copies on purpose")
                elif self._stale_phases == 4:
                    f.add("(later phases with stale uploads are not listed)")
        for c in clients:
            for k, mod in self.ctx.key_module.items():
                if mod in trained:
                    self._client[c][k] = None
        bytes_down, bytes_up = plan.bytes_down, plan.bytes_up
        update, similarity, weights, sqw, sqm = {}, {}, {}, {}, {}
        if up:
            groups: dict[str, list[str]] = {}
            for k in up:
                groups.setdefault(self.ctx.key_module[k], []).append(k)
            acc = UpdateAccumulator(groups, self.template, similarity=phase.similarity, weighting=phase.weighting,
                                    similarity_keys=similarity_keys(self.param_keys, phase.similarity_buffers))
            for c in clients:
                acc.add(c, int(self.ctx.client_samples[c]), self._updates(r, pi, c, up))
            agg = acc.finalize()
            update, similarity, weights = agg.update, agg.similarity, agg.weights
            sqw, sqm = agg.key_sq_norm_weighted, agg.key_sq_norm_mean
            if phase.apply:
                for k in up:
                    self._server[k] = self._next_version
                self._next_version += 1
        else:
            total = sum(self.ctx.client_samples[c] for c in clients)
            weights = {c: self.ctx.client_samples[c] / total for c in clients}
        for c in clients:
            for k in bc:
                self._client[c][k] = self._server[k]
        self.total_bytes += bytes_up + bytes_down
        metrics = {c: {"loss": 1.0 / (1.0 + r) * (1.0 + 0.1 * c), "seconds": 0.0,
                       "samples": int(self.ctx.client_samples[c]), "steps": phase.local_epochs}
                   for c in clients}
        result = PhaseResult(round=r, phase=phase, participants=clients, weights=weights, similarity=similarity,
                             update=update, key_sq_norm_weighted=sqw, key_sq_norm_mean=sqm, bytes_up=bytes_up,
                             bytes_down=bytes_down, client_metrics=metrics)
        return PhaseRecord(r, pi, phase, bytes_up, bytes_down), result

    def _updates(self, r: int, pi: int, c: int, keys) -> dict[str, torch.Tensor]:
        """Client c's synthetic update: a module-specific mix of a direction shared by all clients and its own noise."""
        common = torch.Generator().manual_seed(derive_seed(self.seed, "driver-common", r, pi))
        own = torch.Generator().manual_seed(derive_seed(self.seed, "driver-client", r, pi, c))
        jitter = np.random.default_rng(derive_seed(self.seed, "driver-jitter", r, pi))
        out = {}
        mods = [m for m in self.partition.names if any(self.ctx.key_module[k] == m for k in keys)]
        factor = dict(zip(mods, np.exp(0.3 * jitter.standard_normal(len(mods)))))
        wobble = dict(zip(mods, 0.5 * jitter.standard_normal(len(mods))))
        for k in keys:
            m = self.ctx.key_module[k]
            t = self.template[k]
            numel = sum(self.template[j].numel() for j in self._module_keys[m])
            a = 1.0 / (1.0 + math.exp(-(self._agree_logit[m] + self._agree_slope[m] * r + wobble[m])))
            scale = self._scale[m] * self._decay[m] ** r * factor[m] / math.sqrt(max(numel, 1))
            shared = torch.randn(t.shape, generator=common, dtype=torch.float32)
            noise = torch.randn(t.shape, generator=own, dtype=torch.float32)
            out[k] = ((math.sqrt(a) * shared + math.sqrt(1 - a) * noise) * scale).to(t.dtype)
        return out


def phase_difference(a: Phase, b: Phase) -> str:
    """The fields in which two phases differ, for messages."""
    diffs = [f"{fl.name}: {getattr(a, fl.name)!r} vs {getattr(b, fl.name)!r}" for fl in fields(Phase)
             if getattr(a, fl.name) != getattr(b, fl.name)]
    return "; ".join(diffs) or "(identical)"
