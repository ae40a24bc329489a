"""The federation loop: drives a Strategy over a Transport, aggregates, accounts, evaluates, checkpoints.

It is the only place where strategy decisions turn into bytes: the loop selects the tensors a phase names, counts them
in the ledger per client, streams replies into the accumulator in client-id order, applies the weighted mean, sends the
broadcast, and checkpoints after every round so a killed run resumes to a bitwise-identical end.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from modfl.core.accumulator import similarity_keys
from modfl.core.aggregator import MEAN, Aggregation, Aggregator, check_phase
from modfl.core.codec import CodecMap, Codecs
from modfl.core.coding import KeySpace, ServerCoding
from modfl.core.interrupts import uninterrupted
from modfl.core.ledger import CommLedger
from modfl.core.observer import Observer, Observers, RunStart, moved_bytes
from modfl.core.partition import ModulePartition, parameter_keys
from modfl.core.plan import PhasePlan, build_context, plan_phase
from modfl.core.privacy import CentralDP, Privacy
from modfl.core import integrity
from modfl.core.rundir import DIGEST_KEY, RunDir, atomic_write_text, load_tensors, read_json, save_tensors
from modfl.core.seeding import derive_seed, seed_everything
from modfl.core.nodes import attack_of
from modfl.core.statedict import apply_delta, clamp_variances
from modfl.core.strategy import Phase, PhaseResult, Strategy
from modfl.core.task import Task
from modfl.core.transport import PhaseWork, Transport
from modfl.core.vocabulary import Vocabulary
from modfl.errors import UserError


@dataclass
class RunState:
    next_round: int = 0
    compute_s: dict[int, float] = field(default_factory=dict)
    wall_s: float = 0.0
    stopped: str | None = None
    last_eval: dict | None = None
    dp_releases: int = 0            # Gaussian releases so far (core/privacy.py), the accountant's input


class Federation:
    def __init__(self, *, model: nn.Module, task: Task, strategy: Strategy, transport: Transport,
                 partition: ModulePartition, global_state: dict[str, torch.Tensor], rounds: int, seed: int,
                 local_epochs: int, run_dir: Path | None = None, eval_every: int = 1, budget_bytes: int | None = None,
                 observers: Observers | Sequence[Observer] = (), config: Mapping[str, Any] | None = None,
                 config_hash: str = "", older_hashes: Sequence[str] = (), eval_splits: Sequence[str] | None = None,
                 client_samples: dict[int, int] | None = None, threads: int | None = None,
                 codecs: Codecs | None = None, aggregator: Aggregator | None = None,
                 privacy: Privacy | None = None):
        self.model = model
        # the rule that turns a phase's accepted updates into the global change (core/aggregator.py); the mean
        # (UpdateAccumulator) unless the run names another
        self.aggregator = aggregator or MEAN
        # differential privacy (core/privacy.py): None, or the spec and the accountant the assembly chose
        self.privacy = privacy if privacy is not None and privacy.spec.active else None
        self.threads = threads          # the run's thread count, recorded in checkpoints (a resume reuses it)
        self.run_id: str | None = None  # drawn at the first checkpoint; binds the run's files (core/integrity.py)
        self.task = task
        self.strategy = strategy
        self.transport = transport
        self.partition = partition
        self.global_state = global_state
        self.rounds = rounds
        self.seed = seed
        self.rundir = (run_dir if isinstance(run_dir, RunDir) else RunDir(run_dir)) if run_dir else None
        self.run_dir = self.rundir.path if self.rundir else None
        self.eval_every = eval_every
        self.budget_bytes = budget_bytes
        # who watches the run (docs/architecture.md, "Observers"); they never change what it computes
        self.observers = observers if isinstance(observers, Observers) else Observers(observers)
        self.config = dict(config or {})
        self.config_hash = config_hash
        # the hashes this config's run carries when an older modfl started it (session.identity_hashes): a resume
        # takes the one its checkpoints recorded
        self.older_hashes = tuple(older_hashes)
        self.eval_splits = tuple(eval_splits) if eval_splits else tuple(task.splits)
        # S_m measures what training moved: the parameters; buffers travel and count as bytes, but not for S_m
        # unless a phase asks (docs/architecture.md, "The math")
        self.param_keys = parameter_keys(model)
        self.client_ids = tuple(range(task.num_clients))
        # weights come from enrolment (what the clients declared), never from reading their data on the server
        if client_samples is None:
            client_samples = {c: len(task.client_dataset(c)) for c in self.client_ids}
        self.ctx = build_context(partition, global_state, task.num_clients, client_samples, rounds, local_epochs, seed)
        self.key_module = dict(self.ctx.key_module)
        # codecs (docs/architecture.md, "Codecs"): (uplink, downlink); the server's coding state exists only when one
        # of them is not the identity, so a run without codecs is bitwise the loop it always was
        self.codecs = codecs or Codecs()
        self.space = KeySpace(global_state, self.key_module)
        self.coding = (ServerCoding(self.codecs, self.space, global_state, seed, partition.names)
                       if self.codecs.active else None)
        strategy.setup(self.ctx)
        self.ledger = CommLedger(self.key_module)
        self.state = RunState(compute_s={c: 0.0 for c in self.client_ids})
        self.metrics_lines: list[dict] = []

    def check_first_phase(self) -> None:
        """Plan the next round's first phase on a copy of the strategy, so a strategy that names an unknown module
        (or key, or client) is refused before the untrained-model evaluation and before anything is trained."""
        probe = copy.deepcopy(self.strategy)
        plan = plan_phase(self.ctx, probe.begin_round(self.state.next_round),
                          where=f"strategy {self.strategy.label()}, round {self.state.next_round}")
        self._check_aggregation(self.state.next_round, plan)

    def _check_aggregation(self, r: int, plan: PhasePlan) -> None:
        """The rule can aggregate this phase (enough participants; a rule that holds the updates: enough memory)."""
        if plan.upload and self.privacy is not None and self.privacy.spec.mode == "local" and plan.phase.upload_values:
            raise UserError(f"round {r} phase {plan.phase.name} uploads values (FedLAMA's syncs), which --dp local "
                            "cannot clip as an update; use --dp central or another strategy")
        if plan.upload:
            check_phase(self.aggregator, len(plan.clients), self.global_state, plan.upload,
                        f"round {r} phase {plan.phase.name}")

    # -- the loop -----------------------------------------------------------------------------------------------------------
    def run(self) -> dict:
        """Train the remaining rounds; the observers hear run_start first and, if the run ends by an exception or an
        interrupt, run_aborted and close (a normal end's run_end and close come from session.finish_run)."""
        try:
            self.observers.emit("run_start", self.run_start_info())
            return self._run()
        except BaseException as e:
            self.observers.emit("run_aborted", e)
            self.observers.close()
            raise

    def run_start_info(self) -> RunStart:
        vocab = Vocabulary.of(self.task)
        return RunStart(config=copy.deepcopy(self.config), run_dir=self.run_dir, modules=tuple(self.partition.names),
                        strategy=self.strategy.label(), codec=self.codec_summary(), clients=len(self.client_ids),
                        rounds=self.rounds, start_round=self.state.next_round,
                        history=tuple(copy.deepcopy(self.metrics_lines)), ledger=self.ledger.copy(),
                        primary_metric=self.task.primary_metric, vocabulary=vocab.to_json() if vocab else None)

    def _run(self) -> dict:
        t_start = time.perf_counter() - self.state.wall_s
        if self.state.next_round == 0 and self.eval_every > 0 and not any(
                ln.get("type") == "eval" and ln["round"] == -1 for ln in self.metrics_lines):
            # the untrained model's score, so every run shows what training gained (logged as round -1, 0 bytes)
            self._evaluate(-1, initial=True)
        for r in range(self.state.next_round, self.rounds):
            t_round, cum0 = time.perf_counter(), self.ledger.total()
            if not self._run_round(r):
                break
            self.state.next_round = r + 1
            self.state.wall_s = time.perf_counter() - t_start
            self.observers.emit("round_end", r, {"bytes_cum": self.ledger.total(),
                                                 "bytes_round": self.ledger.total() - cum0,
                                                 "wall_s": time.perf_counter() - t_round})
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
            plan = plan_phase(self.ctx, phase, where=f"strategy {self.strategy.label()}, round {r}")
            cost = self.phase_bytes(plan)
            if self.budget_bytes is not None and self.ledger.total() + cost > self.budget_bytes:
                self.state.stopped = (f"budget: round {r} phase {phase.name} would move {cost / 1e9:.4f} "
                                      f"GB, exceeding the {self.budget_bytes / 1e9:g} GB budget")
                return False
            self._check_aggregation(r, plan)
            if self._privacy_stop(r, plan):
                return False
            self.observers.emit("phase_start", r, pi, phase, len(plan.clients))
            t0, rows0 = time.perf_counter(), len(self.ledger.rows)
            result = self._run_phase(r, pi, plan)
            line = {
                "type": "phase", "round": r, "phase_index": pi, "phase": phase.name,
                "trained": list(plan.trained),
                "uploaded": list(plan.uploaded),
                "similarity": result.similarity,
                "bytes_up": result.bytes_up, "bytes_down": result.bytes_down,
                "bytes_cum": self.ledger.total(),
                "loss": _weighted_loss(result),
                "wall_s": time.perf_counter() - t0,
                "compute_s": sum(m.get("seconds", 0.0) for m in result.client_metrics.values()),
            }
            if len(result.participants) < len(self.client_ids):
                # a sampled phase, or one closed at a deadline: who took part (every client otherwise, not written)
                line["participants"] = list(result.participants)
            if result.aggregate:
                line["aggregate"] = result.aggregate      # a rule other than the mean: who was clipped / selected
            if self.privacy is not None:
                self.state.dp_releases += self.privacy.spec.releases(bool(plan.upload), phase.similarity)
                line["epsilon"] = self.privacy.epsilon_after(self.state.dp_releases)
                line["dp_releases"] = self.state.dp_releases
            self._log(line)
            self.observers.emit("phase_end", line, moved_bytes(self.ledger.rows[rows0:]))
            phase = self.strategy.end_phase(r, phase, result)
            pi += 1
        return True

    def _privacy_stop(self, r: int, plan: PhasePlan) -> bool:
        """--target-epsilon: stop before a phase whose releases would take epsilon past the target."""
        if self.privacy is None or self.privacy.spec.target_epsilon is None:
            return False
        after = self.state.dp_releases + self.privacy.spec.releases(bool(plan.upload), plan.phase.similarity)
        eps = self.privacy.epsilon_after(after)
        if eps <= self.privacy.spec.target_epsilon:
            return False
        self.state.stopped = (f"privacy: round {r} phase {plan.phase.name} would raise epsilon to {eps:.3f}, above "
                              f"the target {self.privacy.spec.target_epsilon:g} (delta {self.privacy.spec.delta:g})")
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

    def phase_bytes(self, plan: PhasePlan) -> int:
        """What the phase's messages will count in the ledger (before any is sent: the budget stop)."""
        if self.coding is None:
            return plan.bytes_total
        down, up = self.coding.phase_bytes(plan.download, plan.broadcast, plan.upload, plan.trained, plan.clients)
        return len(plan.clients) * (down + up)

    def _downlink(self, keys: Sequence[str], clients: Sequence[int], r: int, pi: int, what: str) -> dict:
        """The message that sends `keys` of the global model to `clients` (coded: the server adopts what they get)."""
        if self.coding is None:
            return {k: self.global_state[k] for k in keys}
        return self.coding.send(keys, clients, self.global_state, ("down", r, pi, what))

    def _decoded(self, reply, phase: Phase, up_keys: Sequence[str], trained: Sequence[str],
                 who: str) -> tuple[dict, dict]:
        """(the update the server aggregates, the message as the ledger counts it, in the phase's layout order)."""
        if self.coding is None:
            upd, coded = reply.update, ()
            counted = {k: reply.update[k] for k in up_keys if k in reply.update}
        else:
            upd, coded = self.coding.decode_upload(reply.update, up_keys, trained, who)
            counted = {n: reply.update[n] for n in self.space.layout(up_keys, self.coding.uplink(trained))}
        if phase.upload_values:
            # the update against the server's copy, so mean and spread are taken about one common base (a coded
            # module's upload already is the change since that copy)
            upd = {k: (v - self.global_state[k]) if k not in coded and k in self.global_state and
                   v.shape == self.global_state[k].shape else v for k, v in upd.items()}
        return upd, counted

    def _upload_decoder(self, up_keys: Sequence[str], trained: Sequence[str]):
        """PhaseWork.decode_upload: what the server will aggregate of a reply (None without codecs)."""
        if self.coding is None or not up_keys:
            return None
        coding = self.coding
        return lambda update: coding.decode_upload(update, up_keys, trained, "coded update")[0]

    def _accumulator(self, phase: Phase, up_keys: Sequence[str], clients: int, r: int, pi: int) -> Aggregation:
        groups: dict[str, list[str]] = {}
        for k in up_keys:
            groups.setdefault(self.key_module[k], []).append(k)
        if self.privacy is not None and self.privacy.spec.mode == "central":
            return CentralDP(self.privacy.spec, derive_seed(self.seed, "dp-central", r, pi), groups, self.global_state,
                             similarity=phase.similarity,
                             similarity_keys=similarity_keys(self.param_keys, phase.similarity_buffers))
        return self.aggregator.start(groups, self.global_state, similarity=phase.similarity,
                                     weighting=phase.weighting, clients=clients,
                                     similarity_keys=similarity_keys(self.param_keys, phase.similarity_buffers))

    def _receive(self, r: int, pi: int, phase: Phase, work: PhaseWork, clients: Sequence[int], up_keys: Sequence[str],
                 acc: Aggregation | None) -> tuple[int, dict[int, dict[str, float]], list[int]]:
        """Run the phase on the transport and take its replies in client-id order: check each client's sample count,
        stream its update into `acc` and count its bytes. Returns (bytes up, metrics per client, who answered)."""
        bytes_up = 0
        client_metrics: dict[int, dict[str, float]] = {}
        seen: list[int] = []
        if self.coding is not None and phase.upload_values and up_keys:
            self.coding.check_values_base(clients, up_keys, work.train_modules, f"round {r} phase {phase.name}")
        for reply in self._in_order(self.transport.run_phase(work), clients):
            enrolled = self.ctx.client_samples[reply.client_id]
            if not 0 < reply.num_samples <= enrolled:
                # a client's weight is capped by what it enrolled with, so it cannot outvote the others
                raise UserError(f"round {r} phase {phase.name}: client {reply.client_id} claims {reply.num_samples} "
                                f"samples but enrolled with {enrolled}; its update is refused")
            seen.append(reply.client_id)
            if acc is not None:
                upd, counted = self._decoded(reply, phase, up_keys, work.train_modules,
                                             f"round {r} phase {phase.name}: client {reply.client_id}")
                acc.add(reply.client_id, reply.num_samples, upd)
                # in the plan's order, so the ledger does not depend on how a transport orders a reply's tensors
                bytes_up += self.ledger.record(r, pi, phase.name, "up", reply.client_id, counted)
            self.state.compute_s[reply.client_id] = self.state.compute_s.get(reply.client_id, 0.0) + reply.seconds
            client_metrics[reply.client_id] = dict(reply.metrics, seconds=reply.seconds, samples=reply.num_samples)
            self.observers.emit("client_done", reply.client_id)
        return bytes_up, client_metrics, seen

    def _run_phase(self, r: int, pi: int, plan: PhasePlan) -> PhaseResult:
        phase, clients, up_keys, bc_keys = plan.phase, plan.clients, plan.upload, plan.broadcast
        down = self._downlink(plan.download, clients, r, pi, "download")
        bytes_down = 0
        if down:
            for c in clients:
                bytes_down += self.ledger.record(r, pi, phase.name, "down", c, down)
        uplink = self.coding.uplink(plan.trained) if self.coding is not None else CodecMap()
        work = PhaseWork(r, pi, phase.name, clients, down, plan.trained, plan.train, up_keys,
                         phase.local_epochs, phase.upload_values, upload_layout=self.space.layout(up_keys, uplink),
                         decode_upload=self._upload_decoder(up_keys, plan.trained))
        acc = self._accumulator(phase, up_keys, len(clients), r, pi) if up_keys else None
        bytes_up, client_metrics, seen = self._receive(r, pi, phase, work, clients, up_keys, acc)
        if sorted(seen) != list(clients):
            missing = sorted(set(clients) - set(seen))
            if not missing or set(missing) - set(self.transport.absent()):
                raise RuntimeError(f"phase {phase.name} of round {r}: no reply from clients {missing}")
            # closed at a deadline with a quorum: the phase's participants are those who answered
            clients = tuple(sorted(seen))
            if self.coding is not None:
                self.coding.forget(missing)     # whatever they applied, they get values next time
        if acc is not None:
            agg = acc.finalize()
            if phase.apply:
                apply_delta(self.global_state, agg.update)
                clamp_variances(self.global_state, agg.update)
                if self.coding is not None:
                    self.coding.changed(agg.update)
            similarity, update, weights = agg.similarity, agg.update, agg.weights
            sqw, sqm = agg.key_sq_norm_weighted, agg.key_sq_norm_mean
            # a rule other than the mean says what it did (metrics line); the mean's lines stay as they were
            info = {} if self.aggregator is MEAN and self.privacy is None else {"rule": self.aggregator.spec(),
                                                                                 **agg.info}
        else:
            info = {}
            similarity, update, sqw, sqm = {}, {}, {}, {}
            total = sum(client_metrics[c]["samples"] for c in clients) or 1
            weights = {c: client_metrics[c]["samples"] / total for c in clients}
        bc = self._downlink(bc_keys, clients, r, pi, "broadcast")
        self.transport.broadcast(clients, bc)
        if bc_keys:
            for c in clients:
                bytes_down += self.ledger.record(r, pi, phase.name, "down", c, bc)
        return PhaseResult(round=r, phase=phase, participants=clients, weights=weights, similarity=similarity,
                           update=update, key_sq_norm_weighted=sqw, key_sq_norm_mean=sqm, bytes_up=bytes_up,
                           bytes_down=bytes_down, client_metrics=client_metrics, aggregate=info)

    # -- evaluation ---------------------------------------------------------------------------------------------------------
    def _evaluate(self, r: int, initial: bool = False) -> dict:
        seed_everything(derive_seed(self.seed, "eval", r))
        line: dict[str, Any] = {"type": "eval", "round": r, "bytes_cum": self.ledger.total()}
        # before round 0 every client holds the initial global model, so clients' models need no separate evaluation
        if self.strategy.evaluates_clients and not initial:
            states = self.transport.client_models(r)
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
        self.observers.emit("evaluated", line)
        return line

    # -- persistence ---------------------------------------------------------------------------------------------------------
    def _log(self, line: dict) -> None:
        self.metrics_lines.append(line)
        if self.rundir is not None:
            self.rundir.append_metrics(line)

    def _checkpoint(self, r: int) -> None:
        if self.rundir is None:
            return
        # a Ctrl-C or SIGTERM waits for the whole checkpoint, marker and clean-up included (modfl.core.interrupts)
        with uninterrupted():
            self._write_checkpoint(r)
        self.observers.emit("checkpoint", r, self.rundir.latest)

    def _write_checkpoint(self, r: int) -> None:
        rd = self.rundir
        self.run_id = self.run_id or integrity.new_run_id()
        meta = {"round": str(r), "partition": self.partition.to_json(), "config_hash": self.config_hash,
                "format": "modfl-checkpoint-1", "run_id": self.run_id}
        gpath, cpath = rd.round_files(r)
        record = {"run_id": self.run_id, "global_sha256": save_tensors(gpath, self.global_state, meta)}
        states = self.transport.client_states()
        if states is not None:
            flat = {f"{cid}/{k}": v for cid, st in states.items() for k, v in st.items()}
            record["clients_sha256"] = save_tensors(cpath, flat, meta)
        codec_meta = None
        if self.coding is not None:
            tensors, codec_meta = self.coding.state_dict()
            record["codec_sha256"] = save_tensors(rd.checkpoints / f"round_{r:04d}.codec.safetensors", tensors, meta)
        ledger_text = self.ledger.to_csv()
        atomic_write_text(rd.ledger, ledger_text)
        record["ledger_sha256"] = integrity.text_digest(ledger_text)
        record["metrics_sha256"] = integrity.metrics_digest(self.metrics_lines)
        info = {
            "round": r, "next_round": self.state.next_round, "global": gpath.name,
            "clients": cpath.name if states is not None else None,
            "strategy": self.strategy.state_dict(), "compute_s": {str(k): v for k, v in self.state.compute_s.items()},
            "wall_s": self.state.wall_s, "last_eval": self.state.last_eval, "config_hash": self.config_hash,
            "ledger_rows": len(self.ledger.rows), "metrics_lines": len(self.metrics_lines),
            "threads": self.threads or torch.get_num_threads(), "integrity": record,
        }
        if self.privacy is not None:
            info["dp_releases"] = self.state.dp_releases
        if codec_meta is not None:
            info["codec"] = {"file": f"round_{r:04d}.codec.safetensors", **codec_meta}
        rd.write_json(rd.latest, integrity.seal(info))
        for old in rd.checkpoints.glob("round_*.safetensors"):
            if not old.name.startswith(f"round_{r:04d}."):
                old.unlink(missing_ok=True)

    def resume(self) -> int:
        """Restore the latest checkpoint of run_dir; returns the next round to run. Every file must be this run's, as
        the checkpoint recorded it (`modfl.core.integrity`); the error names the one that is not."""
        assert self.rundir is not None
        rd = self.rundir
        if not rd.latest.exists():
            # killed during round 0: start over, keeping only the (deterministic) evaluation of the untrained model
            self.metrics_lines = [ln for ln in rd.read_metrics() if ln["round"] < 0]
            rd.rewrite_metrics(self.metrics_lines)
            self.transport.resumed(0)
            return 0
        info = self._read_latest()
        record = info.get("integrity") or {}
        self.run_id = record.get("run_id")
        self.transport.resumed(int(info["next_round"]))
        self._restore_global(info, record)
        if info.get("clients"):
            self.transport.load_client_states(self._read_clients(info, record))
        self._restore_coding(info, record)
        self.strategy.load_state_dict(info["strategy"])
        self.state = RunState(next_round=info["next_round"],
                              compute_s={int(k): v for k, v in info["compute_s"].items()},
                              wall_s=info["wall_s"], last_eval=info.get("last_eval"),
                              dp_releases=int(info.get("dp_releases", 0)))
        self.ledger = self._read_ledger(info)
        integrity.check("ledger", integrity.text_digest(self.ledger.to_csv()), record.get("ledger_sha256"), rd.ledger,
                        f"its rows up to round {info['round']} differ from what that checkpoint recorded (a value "
                        "was changed, or the file is another run's)")
        self.metrics_lines = self._read_metrics(info, record)
        rd.rewrite_metrics(self.metrics_lines)
        return self.state.next_round

    def _read_latest(self) -> dict:
        ck = self.rundir.latest
        info = read_json(ck, "; the run cannot be resumed from it")
        if not isinstance(info, dict) or not {"round", "next_round", "global", "strategy", "compute_s",
                                               "wall_s", "ledger_rows"} <= set(info):
            raise UserError(f"{ck} is damaged (fields missing); the run cannot be resumed from it")
        integrity.check_seal(info, ck)
        recorded = info.get("config_hash")
        if recorded != self.config_hash and recorded in self.older_hashes:
            self.config_hash = recorded     # the run keeps the hash its files carry (started before newer parameters)
        if recorded != self.config_hash:
            raise UserError(f"{self.rundir.config} no longer matches the run's checkpoints (it was edited); "
                            "restore it or start a new run")
        return info

    def _checked_file(self, path: Path, info: dict, record: dict, key: str) -> tuple[dict[str, torch.Tensor], dict]:
        """A round file's tensors, refused unless it is the one latest.json recorded: this run, this round, these
        tensors (`key`: its digest in the integrity record)."""
        tensors, meta = load_tensors(path)   # verifies the tensors' own digest
        # a checkpoint copied in from another run, or from another round, carries its own hash, id and round
        if (meta.get("config_hash", self.config_hash) != self.config_hash or meta.get("round") != str(info["round"])
                or meta.get("run_id", self.run_id) != self.run_id):
            raise UserError(f"{path} belongs to another run or round (config hash {meta.get('config_hash')}, round "
                            f"{meta.get('round')}; latest.json expects {self.config_hash}, round {info['round']})")
        integrity.check("tensor", meta.get(DIGEST_KEY, ""), record.get(key), path,
                        "not the file the checkpoint recorded (copied in from elsewhere?)")
        return tensors, meta

    def _restore_global(self, info: dict, record: dict) -> None:
        gpath = self.rundir.checkpoints / info["global"]
        gstate, meta = self._checked_file(gpath, info, record, "global_sha256")
        if ModulePartition.from_json(meta.get("partition", "[]")) != self.partition:
            raise UserError(f"{self.run_dir}: the checkpoint's module partition differs from this model's; "
                            "resume with the same model and preset")
        for k, v in self.global_state.items():
            if k not in gstate or gstate[k].shape != v.shape:
                raise UserError(f"{self.run_dir}: checkpoint tensor {k} is missing or has another shape; "
                                "resume with the same model and preset")
            v.copy_(gstate[k])

    def _restore_coding(self, info: dict, record: dict) -> None:
        """The server's codec state (mirror, residuals, who holds what) as the checkpoint recorded it."""
        saved = info.get("codec")
        if (saved is None) != (self.coding is None):
            raise UserError(f"{self.rundir.latest}: the checkpoint was written "
                            f"{'with' if saved else 'without'} codecs and this run has "
                            f"{'none' if saved else 'some'}; resume with the run's own config")
        if saved is None:
            return
        tensors, _ = self._checked_file(self.rundir.checkpoints / saved["file"], info, record, "codec_sha256")
        self.coding.load_state_dict(tensors, saved)

    def _read_clients(self, info: dict, record: dict) -> dict[int, dict[str, torch.Tensor]]:
        flat, _ = self._checked_file(self.rundir.checkpoints / info["clients"], info, record, "clients_sha256")
        states: dict[int, dict[str, torch.Tensor]] = {}
        for fk, v in flat.items():
            cid, k = fk.split("/", 1)
            states.setdefault(int(cid), {})[k] = v
        return states

    def _read_metrics(self, info: dict, record: dict) -> list[dict]:
        """metrics.jsonl's lines of the completed rounds (a killed run may have logged part of the next one)."""
        rd = self.rundir
        lines = [ln for ln in rd.read_metrics() if ln.get("round", 0) <= info["round"]]
        want = info.get("metrics_lines")     # absent in checkpoints written before the count was stored
        if want is not None and len(lines) != want:
            raise UserError(f"{rd.metrics} has {len(lines)} lines up to round {info['round']}, the checkpoint "
                            f"recorded {want}; the file is damaged (restore it or start a new run)")
        integrity.check("metrics", integrity.metrics_digest(lines), record.get("metrics_sha256"), rd.metrics,
                        f"its lines up to round {info['round']} differ from what that checkpoint recorded (edited, "
                        "or another run's)")
        return lines

    def _read_ledger(self, info: dict) -> CommLedger:
        """The ledger as of the checkpoint: a missing, unparsable or truncated ledger.csv is refused, since resuming
        from it would under-count the bytes moved (and a --budget-gb check would then be wrong)."""
        path = self.rundir.ledger
        try:
            ledger = CommLedger.from_csv(path.read_text(encoding="utf-8"), self.key_module)
        except FileNotFoundError:
            raise UserError(f"{path} is missing; the run's byte counts cannot be restored (restore it or start a "
                            "new run)") from None
        except (ValueError, IndexError, KeyError, UnicodeDecodeError) as e:
            raise UserError(f"{path} is damaged ({e}); restore it or start a new run") from None
        want = int(info["ledger_rows"])
        if len(ledger.rows) < want:
            raise UserError(f"{path} has {len(ledger.rows)} rows, the checkpoint of round {info['round']} recorded "
                            f"{want}; the file is truncated (restore it or start a new run)")
        # rows beyond the checkpoint come from a phase after it (a budget stop writes the ledger at the end)
        ledger.rows = ledger.rows[:want]
        if any(r.round > info["round"] for r in ledger.rows):
            raise UserError(f"{path} does not match the checkpoint of round {info['round']}; the file is damaged")
        return ledger

    # -- reporting -------------------------------------------------------------------------------------------------------------
    def summary(self) -> dict:
        comp = np.array(list(self.state.compute_s.values()) or [0.0])
        total = self.ledger.total()
        return {
            "strategy": self.strategy.label(),
            "codec": self.codec_summary(),
            "aggregate": self.aggregator.spec(),
            "privacy": self.privacy_summary(),
            **({"attack": self.config["attack"]} if attack_of(self.config).active else {}),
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
            # the task's names for its results, so `modfl report` reads them from the run, not from the task's code
            "vocabulary": vocabulary.to_json() if (vocabulary := Vocabulary.of(self.task)) else None,
        }

    def privacy_summary(self) -> dict | None:
        """The DP mechanism and epsilon at delta over every release so far (None without --dp)."""
        if self.privacy is None:
            return None
        p = self.privacy.spec
        return {"mode": p.mode, "noise_multiplier": p.noise_multiplier, "clip": p.clip, "delta": p.delta,
                "releases": self.state.dp_releases, "epsilon": self.privacy.epsilon_after(self.state.dp_releases),
                "target_epsilon": p.target_epsilon}

    def codec_summary(self) -> dict:
        """The codecs as specs, and per direction the modules whose codec is lossless for every tensor they carry
        (`fp16` on float16 tensors; `none` always), so a run says when its compression lost nothing."""
        out: dict[str, Any] = {}
        c = self.codecs
        out["policy"] = c.policy.spec() if c.policy is not None else None
        for direction, codecs in (("up", c.policy.lo if c.policy else c.up), ("down", c.down)):
            out[direction] = codecs.spec() or "none"
            mods = {}
            for k, m in self.key_module.items():
                mods.setdefault(m, []).append(self.space.dtypes[k])
            out[f"lossless_{direction}"] = [m for m in self.partition.names if m in mods and
                                            all(codecs.of(m).lossless_for(d) for d in mods[m])]
        return out

    def save_final(self) -> None:
        """The final model (and iso's client models) and the complete ledger (a run stopped by its budget may have
        moved bytes after its last checkpoint)."""
        if self.rundir is None:
            return
        rd = self.rundir
        meta = {"round": str(self.state.next_round - 1), "partition": self.partition.to_json(),
                "config_hash": self.config_hash, "format": "modfl-checkpoint-1"}
        save_tensors(rd.final, self.global_state, meta)
        atomic_write_text(rd.ledger, self.ledger.to_csv())
        if self.strategy.evaluates_clients:
            states = self.transport.client_models(self.state.next_round - 1) or {}
            save_tensors(rd.final_clients,
                         {f"{cid}/{k}": v for cid, st in states.items() for k, v in st.items()}, meta)


def _weighted_loss(result: PhaseResult) -> float | None:
    vals = [(m.get("loss"), m.get("samples", 1)) for m in result.client_metrics.values()]
    vals = [(l, n) for l, n in vals if l is not None and l == l]
    if not vals:
        return None
    return float(sum(l * n for l, n in vals) / sum(n for _, n in vals))
