"""The federation loop: drives a Strategy over a Transport, aggregates, accounts, evaluates, checkpoints.

It is the only place where strategy decisions turn into bytes: the loop selects the tensors a phase names, counts them
in the ledger per client, streams replies into the accumulator in client-id order, applies the weighted mean, sends the
broadcast, and checkpoints after every round so a killed run resumes to a bitwise-identical end.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch import nn

from modfl.core.accumulator import UpdateAccumulator
from modfl.core.ledger import CommLedger
from modfl.core.partition import ModulePartition, is_travelling
from modfl.core.rundir import (atomic_write_text, load_tensors, save_tensors)
from modfl.core.seeding import derive_seed, seed_everything
from modfl.core.statedict import apply_delta
from modfl.core.strategy import Phase, PhaseResult, Strategy, StrategyContext
from modfl.core.task import Task
from modfl.core.transport import PhaseWork, Transport
from modfl.errors import UserError


@dataclass
class Hooks:
    """Progress callbacks (the CLI's rich display); all optional."""
    phase_start: Callable[[int, int, Phase, int], None] | None = None
    client_done: Callable[[int], None] | None = None
    phase_end: Callable[[dict], None] | None = None
    evaluated: Callable[[dict], None] | None = None


@dataclass
class RunState:
    next_round: int = 0
    compute_s: dict[int, float] = field(default_factory=dict)
    wall_s: float = 0.0
    stopped: str | None = None
    last_eval: dict | None = None


class Federation:
    def __init__(self, *, model: nn.Module, task: Task, strategy: Strategy, transport: Transport,
                 partition: ModulePartition, global_state: dict[str, torch.Tensor], rounds: int, seed: int,
                 local_epochs: int, run_dir: Path | None = None, eval_every: int = 1, budget_bytes: int | None = None,
                 hooks: Hooks | None = None, config_hash: str = "", eval_splits: Sequence[str] | None = None):
        self.model = model
        self.task = task
        self.strategy = strategy
        self.transport = transport
        self.partition = partition
        self.global_state = global_state
        self.rounds = rounds
        self.seed = seed
        self.run_dir = Path(run_dir) if run_dir else None
        self.eval_every = eval_every
        self.budget_bytes = budget_bytes
        self.hooks = hooks or Hooks()
        self.config_hash = config_hash
        self.eval_splits = tuple(eval_splits) if eval_splits else tuple(task.splits)
        partition.validate(global_state.keys())
        self.key_module = {k: partition.module_of(k) for k, v in global_state.items() if is_travelling(v)}
        # S_m measures what training moved: the parameters; buffers travel and count as bytes, but not for S_m
        # unless a phase asks (docs/architecture.md, "The math")
        self.param_keys = frozenset(n for n, _ in model.named_parameters(remove_duplicate=False))
        key_bytes = {k: global_state[k].numel() * global_state[k].element_size() for k in self.key_module}
        module_bytes = {m: 0 for m in partition.names}
        for k, b in key_bytes.items():
            module_bytes[self.key_module[k]] += b
        self.client_ids = tuple(range(task.num_clients))
        self.ctx = StrategyContext(
            partition=partition, module_bytes=module_bytes, key_bytes=key_bytes, key_module=self.key_module,
            num_clients=task.num_clients,
            client_samples={c: len(task.client_dataset(c)) for c in self.client_ids},
            rounds=rounds, local_epochs=local_epochs, seed=seed,
            key_shapes={k: tuple(global_state[k].shape) for k in self.key_module})
        strategy.setup(self.ctx)
        self.ledger = CommLedger(self.key_module)
        self.state = RunState(compute_s={c: 0.0 for c in self.client_ids})
        self.metrics_lines: list[dict] = []

    # -- selection helpers ----------------------------------------------------------------------------------------------
    def _keys(self, modules: tuple[str, ...], explicit: tuple[str, ...] | None) -> tuple[str, ...]:
        if explicit is not None:
            bad = [k for k in explicit if k not in self.key_module]
            if bad:
                raise ValueError(f"phase names unknown or non-travelling keys: {bad[:3]}")
            return tuple(explicit)
        return tuple(self.partition.keys_of(self.global_state, modules))

    def _bytes(self, keys: Sequence[str]) -> int:
        return int(sum(self.ctx.key_bytes[k] for k in keys))

    # -- the loop -----------------------------------------------------------------------------------------------------------
    def run(self) -> dict:
        t_start = time.perf_counter() - self.state.wall_s
        if self.state.next_round == 0 and self.eval_every > 0 and not any(
                ln.get("type") == "eval" and ln["round"] == -1 for ln in self.metrics_lines):
            # the untrained model's score, so every run shows what training gained (logged as round -1, 0 bytes)
            self._evaluate(-1, initial=True)
        for r in range(self.state.next_round, self.rounds):
            if not self._run_round(r):
                break
            self.state.next_round = r + 1
            self.state.wall_s = time.perf_counter() - t_start
            if self._eval_due(r):
                self._evaluate(r)
            self._checkpoint(r)
        self.state.wall_s = time.perf_counter() - t_start
        if self.state.last_eval is None or self.state.last_eval.get("round") != self.state.next_round - 1:
            if self.state.next_round > 0 or self.state.stopped:
                self._evaluate(self.state.next_round - 1)
        return self.summary()

    def _eval_due(self, r: int) -> bool:
        return r == self.rounds - 1 or (self.eval_every > 0 and (r + 1) % self.eval_every == 0)

    def _run_round(self, r: int) -> bool:
        phase: Phase | None = self.strategy.begin_round(r)
        pi = 0
        while phase is not None:
            clients = tuple(sorted(phase.clients if phase.clients is not None else self.client_ids))
            down_keys = self._keys(phase.download, phase.download_keys)
            up_keys = self._keys(phase.upload, phase.upload_keys)
            bc_keys = self._keys(phase.broadcast_after, phase.broadcast_keys)
            planned = len(clients) * (self._bytes(down_keys) + self._bytes(up_keys) + self._bytes(bc_keys))
            if self.budget_bytes is not None and self.ledger.total() + planned > self.budget_bytes:
                self.state.stopped = (f"budget: round {r} phase {phase.name} would move {planned / 1e9:.4f} GB, "
                                      f"exceeding the {self.budget_bytes / 1e9:g} GB budget")
                return False
            if self.hooks.phase_start:
                self.hooks.phase_start(r, pi, phase, len(clients))
            t0 = time.perf_counter()
            result = self._run_phase(r, pi, phase, clients, down_keys, up_keys, bc_keys)
            line = {
                "type": "phase", "round": r, "phase_index": pi, "phase": phase.name,
                "trained": list(phase.train) if phase.train_keys is None else sorted({self.key_module[k] for k in phase.train_keys}),
                "uploaded": sorted({self.key_module[k] for k in up_keys}, key=self.partition.names.index),
                "similarity": result.similarity,
                "bytes_up": result.bytes_up, "bytes_down": result.bytes_down,
                "bytes_cum": self.ledger.total(),
                "loss": _weighted_loss(result),
                "wall_s": time.perf_counter() - t0,
                "compute_s": sum(m.get("seconds", 0.0) for m in result.client_metrics.values()),
            }
            self._log(line)
            if self.hooks.phase_end:
                self.hooks.phase_end(line)
            phase = self.strategy.end_phase(r, phase, result)
            pi += 1
        return True

    @staticmethod
    def _in_order(replies, clients):
        """Yield replies in client-id order, whatever order the transport delivers them in.

        An in-order transport (the memory one) streams straight through; a reply that arrives early waits until every
        lower id has been yielded, so the sums are the same float additions in the same order (bitwise) either way.
        """
        expected = list(clients)
        held: dict[int, Any] = {}
        received: set[int] = set()
        i = 0
        for reply in replies:
            cid = reply.client_id
            if cid not in clients or cid in received:
                raise RuntimeError(f"transport returned an unexpected reply from client {cid}")
            received.add(cid)
            held[cid] = reply
            while i < len(expected) and expected[i] in held:
                yield held.pop(expected[i])
                i += 1
        # clients that never answered are reported by the caller; yield what arrived after a gap, still in order
        for cid in sorted(held):
            yield held[cid]

    def _run_phase(self, r, pi, phase, clients, down_keys, up_keys, bc_keys) -> PhaseResult:
        down = {k: self.global_state[k] for k in down_keys}
        bytes_down = 0
        if down:
            for c in clients:
                bytes_down += self.ledger.record(r, pi, phase.name, "down", c, down)
        work = PhaseWork(r, pi, phase.name, clients, down, tuple(phase.train), phase.train_keys, up_keys,
                         phase.local_epochs, phase.upload_values)
        acc = None
        if up_keys:
            groups: dict[str, list[str]] = {}
            for k in up_keys:
                groups.setdefault(self.key_module[k], []).append(k)
            acc = UpdateAccumulator(groups, self.global_state, similarity=phase.similarity, weighting=phase.weighting,
                                    similarity_keys=None if phase.similarity_buffers else self.param_keys)
        bytes_up = 0
        client_metrics: dict[int, dict[str, float]] = {}
        seen: list[int] = []
        for reply in self._in_order(self.transport.run_phase(work), clients):
            seen.append(reply.client_id)
            if acc is not None:
                upd = reply.update
                if phase.upload_values:
                    # the update against the server's copy, so mean and spread are taken about one common base
                    upd = {k: (v - self.global_state[k]) if k in self.global_state and
                           v.shape == self.global_state[k].shape else v for k, v in upd.items()}
                acc.add(reply.client_id, reply.num_samples, upd)
                bytes_up += self.ledger.record(r, pi, phase.name, "up", reply.client_id, reply.update)
            self.state.compute_s[reply.client_id] = self.state.compute_s.get(reply.client_id, 0.0) + reply.seconds
            client_metrics[reply.client_id] = dict(reply.metrics, seconds=reply.seconds, samples=reply.num_samples)
            if self.hooks.client_done:
                self.hooks.client_done(reply.client_id)
        if sorted(seen) != list(clients):
            missing = sorted(set(clients) - set(seen))
            raise RuntimeError(f"phase {phase.name} of round {r}: no reply from clients {missing}")
        if acc is not None:
            agg = acc.finalize()
            if phase.apply:
                apply_delta(self.global_state, agg.update)
            similarity, update, weights = agg.similarity, agg.update, agg.weights
            sqw, sqm = agg.key_sq_norm_weighted, agg.key_sq_norm_mean
        else:
            similarity, update, sqw, sqm = {}, {}, {}, {}
            total = sum(client_metrics[c]["samples"] for c in clients) or 1
            weights = {c: client_metrics[c]["samples"] / total for c in clients}
        if bc_keys:
            bc = {k: self.global_state[k] for k in bc_keys}
            self.transport.broadcast(clients, bc)
            for c in clients:
                bytes_down += self.ledger.record(r, pi, phase.name, "down", c, bc)
        return PhaseResult(round=r, phase=phase, participants=clients, weights=weights, similarity=similarity,
                           update=update, key_sq_norm_weighted=sqw, key_sq_norm_mean=sqm, bytes_up=bytes_up,
                           bytes_down=bytes_down, client_metrics=client_metrics)

    # -- evaluation ---------------------------------------------------------------------------------------------------------
    def _evaluate(self, r: int, initial: bool = False) -> dict:
        seed_everything(derive_seed(self.seed, "eval", r))
        line: dict[str, Any] = {"type": "eval", "round": r, "bytes_cum": self.ledger.total()}
        # before round 0 every client holds the initial global model, so clients' models need no separate evaluation
        if self.strategy.evaluates_clients and not initial:
            states = self.transport.client_states()
            if states is None:
                raise RuntimeError("this strategy evaluates clients' models, but the transport cannot provide them")
            per_client = []
            for cid in sorted(states):
                self.model.load_state_dict(states[cid])
                self.model.eval()
                with torch.no_grad():
                    per_client.append(self.task.evaluate_splits(self.model, self.eval_splits))
            for s in per_client[0]:
                for key in per_client[0][s]:
                    vals = np.array([pc[s][key] for pc in per_client], dtype=float)
                    line[f"{s}/{key}"] = float(vals.mean())
                    line[f"{s}/{key}_std"] = float(vals.std())
        else:
            self.model.load_state_dict(self.global_state)
            self.model.eval()
            with torch.no_grad():
                for s, metrics in self.task.evaluate_splits(self.model, self.eval_splits).items():
                    for key, v in metrics.items():
                        line[f"{s}/{key}"] = float(v)
        self.state.last_eval = line
        self._log(line)
        if self.hooks.evaluated:
            self.hooks.evaluated(line)
        return line

    # -- persistence ---------------------------------------------------------------------------------------------------------
    def _log(self, line: dict) -> None:
        self.metrics_lines.append(line)
        if self.run_dir is not None:
            with open(self.run_dir / "metrics.jsonl", "a", encoding="utf-8") as f:
                f.write(json.dumps(line) + "\n")

    def _checkpoint(self, r: int) -> None:
        if self.run_dir is None:
            return
        ck = self.run_dir / "checkpoints"
        meta = {"round": str(r), "partition": self.partition.to_json(), "config_hash": self.config_hash,
                "format": "modfl-checkpoint-1"}
        gpath, cpath = ck / f"round_{r:04d}.safetensors", ck / f"round_{r:04d}.clients.safetensors"
        save_tensors(gpath, self.global_state, meta)
        states = self.transport.client_states()
        if states is not None:
            flat = {f"{cid}/{k}": v for cid, st in states.items() for k, v in st.items()}
            save_tensors(cpath, flat, meta)
        atomic_write_text(self.run_dir / "ledger.csv", self.ledger.to_csv())
        info = {
            "round": r, "next_round": self.state.next_round, "global": gpath.name,
            "clients": cpath.name if states is not None else None,
            "strategy": self.strategy.state_dict(), "compute_s": {str(k): v for k, v in self.state.compute_s.items()},
            "wall_s": self.state.wall_s, "last_eval": self.state.last_eval, "config_hash": self.config_hash,
            "ledger_rows": len(self.ledger.rows),
        }
        atomic_write_text(ck / "latest.json", json.dumps(info, indent=1))
        for old in ck.glob("round_*.safetensors"):
            if not old.name.startswith(f"round_{r:04d}."):
                old.unlink(missing_ok=True)

    def resume(self) -> int:
        """Restore the latest checkpoint of run_dir; returns the next round to run."""
        assert self.run_dir is not None
        ck = self.run_dir / "checkpoints" / "latest.json"
        if not ck.exists():
            # killed during round 0: start over, keeping only the (deterministic) evaluation of the untrained model
            mpath = self.run_dir / "metrics.jsonl"
            if mpath.exists():
                kept = [ln for ln in mpath.read_text().splitlines() if ln.strip() and json.loads(ln)["round"] < 0]
                atomic_write_text(mpath, "".join(ln + "\n" for ln in kept))
                self.metrics_lines = [json.loads(ln) for ln in kept]
            return 0
        info = json.loads(ck.read_text())
        if info.get("config_hash") != self.config_hash:
            raise UserError(f"{self.run_dir}: config.toml no longer matches the run's checkpoints (it was edited); "
                            "restore it or start a new run")
        gstate, meta = load_tensors(self.run_dir / "checkpoints" / info["global"])
        if ModulePartition.from_json(meta.get("partition", "[]")) != self.partition:
            raise UserError(f"{self.run_dir}: the checkpoint's module partition differs from this model's; "
                            "resume with the same model and preset")
        for k, v in self.global_state.items():
            if k not in gstate or gstate[k].shape != v.shape:
                raise UserError(f"{self.run_dir}: checkpoint tensor {k} is missing or has another shape; "
                                "resume with the same model and preset")
            v.copy_(gstate[k])
        if info.get("clients"):
            flat, _ = load_tensors(self.run_dir / "checkpoints" / info["clients"])
            states: dict[int, dict[str, torch.Tensor]] = {}
            for fk, v in flat.items():
                cid, k = fk.split("/", 1)
                states.setdefault(int(cid), {})[k] = v
            self.transport.load_client_states(states)
        self.strategy.load_state_dict(info["strategy"])
        self.state = RunState(next_round=info["next_round"],
                              compute_s={int(k): v for k, v in info["compute_s"].items()},
                              wall_s=info["wall_s"], last_eval=info.get("last_eval"))
        led_path = self.run_dir / "ledger.csv"
        self.ledger = CommLedger.from_csv(led_path.read_text(), self.key_module)
        self.ledger.rows = self.ledger.rows[:info["ledger_rows"]]
        # keep only metrics of completed rounds (a killed run may have logged part of the next one)
        mpath = self.run_dir / "metrics.jsonl"
        if mpath.exists():
            kept = [ln for ln in mpath.read_text().splitlines()
                    if ln.strip() and json.loads(ln)["round"] <= info["round"]]
            atomic_write_text(mpath, "".join(ln + "\n" for ln in kept))
            self.metrics_lines = [json.loads(ln) for ln in kept]
        return self.state.next_round

    # -- reporting -------------------------------------------------------------------------------------------------------------
    def summary(self) -> dict:
        comp = np.array(list(self.state.compute_s.values()) or [0.0])
        total = self.ledger.total()
        return {
            "strategy": self.strategy.label(),
            "rounds_completed": self.state.next_round,
            "rounds_planned": self.rounds,
            "clients": len(self.client_ids),
            "bytes_total": total,
            "bytes_up": self.ledger.total("up"),
            "bytes_down": self.ledger.total("down"),
            "gb_total": total / 1e9,
            "compute_s_mean": float(comp.mean()),
            "compute_s_max": float(comp.max()),
            "wall_s": self.state.wall_s,
            "stopped": self.state.stopped,
            "final_eval": self.state.last_eval,
            "initial_eval": next((ln for ln in self.metrics_lines if ln.get("type") == "eval" and ln["round"] == -1),
                                 None),
        }

    def save_final(self) -> None:
        if self.run_dir is None:
            return
        meta = {"round": str(self.state.next_round - 1), "partition": self.partition.to_json(),
                "config_hash": self.config_hash, "format": "modfl-checkpoint-1"}
        save_tensors(self.run_dir / "final.safetensors", self.global_state, meta)
        if self.strategy.evaluates_clients:
            states = self.transport.client_states() or {}
            save_tensors(self.run_dir / "final_clients.safetensors",
                         {f"{cid}/{k}": v for cid, st in states.items() for k, v in st.items()}, meta)


def _weighted_loss(result: PhaseResult) -> float | None:
    vals = [(m.get("loss"), m.get("samples", 1)) for m in result.client_metrics.values()]
    vals = [(l, n) for l, n in vals if l is not None and l == l]
    if not vals:
        return None
    return float(sum(l * n for l, n in vals) / sum(n for _, n in vals))
