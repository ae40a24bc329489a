"""The server side of a file-drop federation: the `filedrop` Transport (docs/filedrop.md, "Rounds").

Per phase the server publishes one signed work file (what to train, the tensors to download), then collects the
participants' signed updates from their outboxes, and after aggregation publishes one signed broadcast file (possibly
without tensors: it also marks that the phase closed). It never reads a client's data or state.

Every step is idempotent. The federation loop checkpoints after each round; a killed server resumes from the last
checkpoint and replays the round it was in: it re-publishes byte-identical work files (packing is deterministic),
re-reads the same updates and re-aggregates them in client-id order, so nothing is counted twice and the result is
bitwise that of an uninterrupted run. A phase closed at its deadline records its participants in the server's state
directory (never in the drop), so a replay closes it the same way.
"""

from __future__ import annotations

import os
import secrets
import shutil
import time
from pathlib import Path
from typing import Callable, Iterator, Mapping, Sequence

import torch

from modfl.core.closing import Closing, Closures
from modfl.core.screening import Unusable, decoded_for_screening, unusable_values
from modfl.core.codec import layout_bytes
from modfl.core.observer import RunPaused
from modfl.core.transport import PhaseWork, Reply, Transport
from modfl.errors import UserError
from modfl.transports.filedrop.atomic import atomic_write, fsync_dir
from modfl.transports.filedrop.enrolment import ServerState
from modfl.transports.filedrop.faults import kill_point
from modfl.transports.filedrop.layout import DropLayout, scan
from modfl.transports.filedrop.keys import fingerprint
from modfl.transports.filedrop.message import (Incomplete, Limits, Rejected, digest, open_message, pack, peek, publish,
                                               spec_of, tensors_digest)
from modfl.transports.filedrop.names import SERVER
from modfl.transports.filedrop.quarantine import QuarantineBook, QuarantineLimits

CONFIG_FILE = "config.safetensors"
HEADER_SLACK = 1 << 20
# per tensor of the model, room in a header for its entry and its name listed in a body (a paper update's header is
# 23 kB for 224 tensors): the header limit stays near 1 MiB, so parsing a hostile one costs little
HEADER_PER_TENSOR = 4 * 96
TRIAL_SUFFIX = ".trial"         # an outbox file linked into the state directory, until it verifies


def limits_for(layout: Mapping[str, tuple]) -> Limits:
    """Size limits of a file carrying the tensors of `layout` (name -> (shape, dtype)): their payload bytes
    (`modfl.core.codec.layout_bytes`, what the ledger counts) plus room for the header."""
    header = HEADER_SLACK + HEADER_PER_TENSOR * len(layout) + 4 * sum(len(k) for k in layout)
    return Limits(max_header_bytes=min(header, Limits().max_header_bytes),
                  max_file_bytes=layout_bytes(layout) + header + 8)


class DropPending(RunPaused):
    """`--once`: the phase is waiting for updates; the step is over (run the server again later)."""

    def __init__(self, round: int, phase: int | None, waiting: Sequence[str]):
        what = f"round {round} phase {phase}" if phase is not None else f"round {round} evaluation"
        super().__init__(f"{what}: waiting for {', '.join(waiting)}")
        self.round, self.phase, self.waiting = round, phase, list(waiting)


def config_path(layout: DropLayout) -> Path:
    return layout.root / CONFIG_FILE


def publish_config(layout: DropLayout, st: ServerState, config: Mapping, clients: Sequence[str]) -> None:
    """The run's configuration and the client order, signed: a client builds its model and trainer from it."""
    data = pack("config", {}, {"federation": st.federation, "round": 0, "phase": 0, "sender": SERVER, "base": "",
                               "body": {"config": config, "clients": list(clients)}}, st.key)
    path = config_path(layout)
    if path.exists():
        if path.read_bytes() == data:
            return
        raise UserError(f"{path}: the drop already holds another federation's configuration; use an empty drop")
    publish(path, data)


def read_config(layout: DropLayout, federation: str, server_key) -> tuple[dict, list[str]]:
    path = config_path(layout)
    try:
        msg = open_message(path, server_key, {"federation": federation, "kind": "config", "sender": SERVER,
                                              "round": 0, "phase": 0, "base": None})
    except Incomplete:
        # Incomplete (a UserError: one line for a single step) so that a watching client waits for it instead
        raise Incomplete(f"{path}: not there yet (the server has not published the federation, or the drop is still "
                        "syncing); try again later") from None
    except Rejected as e:
        # the drop's own (unverified) word on whose it is, only to tell a wrong drop folder from a wrong bundle
        try:
            theirs = peek(path).get("federation")
        except (Incomplete, Rejected):
            theirs = None
        if theirs is not None and theirs != federation:
            raise UserError(f"{path}: this drop belongs to federation {theirs[:40]!r}, the bundle to {federation!r}; "
                            "wrong drop folder or wrong bundle") from None
        raise UserError(f"{path}: refused ({e.reason}); not the configuration of this bundle's server "
                        f"({fingerprint(server_key)}): wrong bundle, or the file was altered") from None
    return dict(msg.body["config"]), list(msg.body["clients"])


class FileDropTransport(Transport):
    """Server side of the drop. `clients[i]` is the drop name of federation client i (enrolment order).

    deadline_s/quorum: a phase closes when every participant answered, or once `deadline_s` seconds have passed since
    its work file was published and at least `quorum` answered. `once`: never wait; raise DropPending instead.
    `spawn(names, round, phase)`: run those clients' steps now (local subprocess clients of `modfl train`).
    `quarantine`: the quarantine's limits (default `QuarantineLimits()`, or those this server home last used).
    """

    def __init__(self, layout: DropLayout, state: ServerState, clients: Sequence[str],
                 template: Mapping[str, torch.Tensor], *, deadline_s: float | None = None, quorum: int | None = None,
                 poll_s: float = 2.0, once: bool = False,
                 spawn: Callable[[list[str], int, int], None] | None = None,
                 log: Callable[[str], None] | None = None, quarantine: QuarantineLimits | None = None):
        self.layout, self.st, self.names = layout, state, list(clients)
        self.template = template
        self.closing, self.poll_s, self.once = Closing(deadline_s, quorum), poll_s, once
        # recorded in the server's state directory, never in the drop
        self.closures = Closures(state.state_dir / "closures", lambda c: self.names[c], atomic_write)
        self.spawn, self.log = spawn, log or (lambda msg: None)
        self._phase: tuple[int, int, str, str, tuple[int, ...]] | None = None
        self._absent: tuple[int, ...] = ()
        self._models: tuple[int, dict[int, dict[str, torch.Tensor]]] | None = None
        self._unsynced: list[Path] = []
        self.limits = limits_for({k: (tuple(t.shape), t.dtype) for k, t in template.items()})
        self.book = QuarantineBook(state.state_dir, layout, quarantine, self.log)
        layout.create(self.names)
        self._clear_trials()

    def enrolled(self) -> dict[int, int]:
        """Federation client i's enrolled sample count: its weight, and the most its updates may claim."""
        return {i: self.st.clients[n].samples for i, n in enumerate(self.names)}

    # -- helpers ------------------------------------------------------------------------------------------------------------
    def _fields(self, r: int, p: int, name: str, base: str, body: dict) -> dict:
        return {"federation": self.st.federation, "round": r, "phase": p, "phase_name": name, "sender": SERVER,
                "base": base, "body": body}

    def _publish_once(self, path: Path, data: bytes) -> None:
        if path.exists():
            if path.read_bytes() != data:
                raise UserError(f"{path}: differs from what this server publishes for that phase; the drop belongs "
                                "to another run (use an empty drop per federation)")
            return
        publish(path, data)

    # -- accepted files, kept until their round is checkpointed -------------------------------------------------------------
    @property
    def _accepted_dir(self) -> Path:
        return self.st.state_dir / "accepted"

    def _prune_accepted(self, before_round: int | None) -> None:
        """Forget the kept files of rounds before `before_round` (all with None): the loop checkpoints a round before
        it starts the next one, so a restart never replays them again."""
        if not self._accepted_dir.is_dir():
            return
        for d in self._accepted_dir.iterdir():
            if d.name.startswith("r") and d.name[1:].isdigit() and (before_round is None or int(d.name[1:]) < before_round):
                shutil.rmtree(d, ignore_errors=True)

    def _clear_trials(self) -> None:
        """Remove trial copies a killed server left beside the kept files: never verified, never read."""
        if not self._accepted_dir.is_dir():
            return
        for d in self._accepted_dir.iterdir():
            if d.is_dir():
                for f in d.iterdir():
                    if f.name.endswith(TRIAL_SUFFIX):
                        f.unlink(missing_ok=True)

    def _take(self, name: str, r: int, path: Path, expect: Mapping, spec, check=None, limits: Limits | None = None):
        """Client `name`'s verified message at `path` (an outbox file of round `r`), or None while it is missing or
        incomplete; a Rejected one is quarantined.

        What the server accepted is kept in its state directory (a hard link to the drop's file, a copy across file
        systems) until the round is checkpointed, and a restart reads the kept file first: a replay then aggregates
        exactly what the killed server did, even if the drop has lost the file since (the robot deleted its own copy
        once the broadcast arrived, a sync tool removed it). The link is made under a temporary name, verified, and
        renamed to the kept name only once it verified: what a restart reads under that name is what was accepted,
        whatever replaced the drop's file meanwhile, and a file that fails (or kills the server) is never kept."""
        key = self.st.client_key(name)
        kept = self._accepted_dir / f"r{r:04d}" / f"{name}.{path.name}"
        limits = limits or self.limits
        msg = self._read_kept(kept, key, expect, spec, check, limits)
        if msg is not None or not os.path.lexists(path) or self.book.known(path) is not None:
            return msg
        try:
            before = os.lstat(path)
            trial = self._trial_copy(path, kept)
        except FileNotFoundError:
            return None                            # gone between the look and the link
        try:
            msg = self._verify(trial or path, key, expect, spec, check, limits)
        except Incomplete:
            return None
        except Rejected as e:
            self._refuse(name, path, trial or path, before, e.reason)
            return None
        finally:
            if msg is None and trial is not None:
                trial.unlink(missing_ok=True)
        if trial is not None:
            os.replace(trial, kept)                # verified: only now under the name a restart reads
            self._unsynced.append(kept)
        return msg

    def _verify(self, path: Path, key, expect: Mapping, spec, check, limits: Limits):
        msg = open_message(path, key, expect, limits, spec=spec)
        if check is not None:
            check(msg)
        return msg

    def _read_kept(self, kept: Path, key, expect: Mapping, spec, check, limits: Limits):
        """The message this server accepted earlier (a restart), or None."""
        if not kept.exists():
            return None
        try:
            msg = self._verify(kept, key, expect, spec, check, limits)
        except (Incomplete, Rejected):
            kept.unlink(missing_ok=True)           # not ours (the state directory was tampered with): read the drop
            return None
        # synced again before this run publishes anything from it: a `serve --once` that kept it may have exited
        # waiting, before any sync
        self._unsynced.append(kept)
        return msg

    @staticmethod
    def _trial_copy(path: Path, kept: Path) -> Path | None:
        """The drop's file hard-linked (copied across file systems) under a trial name beside `kept`
        (`<kept name>.<hex>.trial`, which a restart never reads), or None when nothing can be kept (e.g. a full disk:
        the drop's file is verified instead). FileNotFoundError: it is gone."""
        trial = kept.with_name(f"{kept.name}.{secrets.token_hex(6)}{TRIAL_SUFFIX}")
        try:
            kept.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(path, trial, follow_symlinks=False)
            except FileNotFoundError:
                raise
            except OSError:
                shutil.copyfile(path, trial, follow_symlinks=False)
            return trial
        except FileNotFoundError:
            trial.unlink(missing_ok=True)
            raise
        except OSError:
            trial.unlink(missing_ok=True)
            return None

    def _refuse(self, name: str, path: Path, verified: Path, before: os.stat_result, reason: str) -> None:
        """Quarantine the drop's file at `path`, refused as `verified` (its trial copy, or itself), and remember its
        bytes; unless it was replaced meanwhile (a sync finishing): the new file is read at the next look."""
        try:
            now = os.lstat(path)
        except FileNotFoundError:
            return
        if ((now.st_dev, now.st_ino, now.st_size, now.st_mtime_ns)
                != (before.st_dev, before.st_ino, before.st_size, before.st_mtime_ns)):
            return
        got = self.book.key(verified)
        reason = reason.replace(verified.name, path.name, 1)          # the drop's name, not the trial copy's
        self.book.put(path, reason, key=got[0] if got else None, say=f"quarantined {path.name} of {name}: {reason}")

    def _sync_kept(self) -> None:
        """Make the kept files durable before anything built from them is published (a broadcast, an evaluation): a
        power cut must not lose what a replay of that output will look for. Once per phase, not per file: one
        directory sync for all of them, and fsyncing a hard link of a file the client already synced costs nothing."""
        dirs = set()
        for f in self._unsynced:
            try:
                fd = os.open(f, os.O_RDONLY)
            except FileNotFoundError:
                continue
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
            dirs.add(f.parent)
        for d in sorted(dirs):
            fsync_dir(d)
        self._unsynced = []

    # -- Transport -----------------------------------------------------------------------------------------------------------
    def run_phase(self, work: PhaseWork) -> Iterator[Reply]:
        r, p = work.round, work.phase_index
        self.closing.check_reachable(len(work.clients), f"round {r} phase {p}")
        if p == 0:
            self._prune_accepted(r)
        body = {"clients": [self.names[c] for c in work.clients], "train_modules": list(work.train_modules),
                "train_keys": None if work.train_keys is None else list(work.train_keys),
                "upload_keys": list(work.upload_keys), "local_epochs": work.local_epochs,
                "upload_values": work.upload_values, "download_digest": tensors_digest(work.download)}
        data = pack("work", dict(work.download), self._fields(r, p, work.phase_name, "", body), self.st.key)
        wpath = self.layout.work_path(r, p)
        self._publish_once(wpath, data)
        wd = digest(data)
        self._phase = (r, p, work.phase_name, wd, tuple(work.clients))
        self._absent = ()
        wanted = list(work.clients)
        closed = self.closures.participants(r, p, wanted)
        if closed is not None:
            # a replay of a phase closed at its deadline: the same participants, and the same absentees reported to
            # the loop (it refuses a phase that lacks a reply the transport did not give up on)
            wanted, self._absent = closed
        spec, limits = self._update_spec(work)
        pending = set(wanted)
        if self.spawn is not None:
            self.spawn([self.names[c] for c in sorted(pending)], r, p)
        published = os.stat(wpath).st_mtime
        announced: set[int] = set()
        while True:
            for c in sorted(pending):
                reply = self._read_update(c, work, wd, spec, limits)
                if reply is not None:
                    pending.discard(c)
                    yield reply
                    kill_point(f"accepted:{self.names[c]}:r{r:04d}-p{p}")
            self._sweep(r, p)
            if not pending:
                return
            if closed is not None:
                raise UserError(f"{self.closures.path(r, p)}: records participants whose updates are gone from the "
                                "drop; restore them or start a new federation")
            waited = time.time() - published
            arrived = len(wanted) - len(pending)
            if self.closing.due(waited, arrived):
                got = [c for c in wanted if c not in pending]
                self.closures.record(r, p, got, sorted(pending))
                self.log(f"round {r} phase {p}: deadline reached, closing with {len(got)} of {len(wanted)} "
                         f"(absent: {', '.join(self.names[c] for c in sorted(pending))})")
                self._absent = tuple(sorted(pending))
                return
            if self.once:
                raise DropPending(r, p, [self.names[c] for c in sorted(pending)])
            if announced != pending:
                # once per change, not per poll: the operator sees who holds the phase up
                self.log(f"round {r} phase {p}: waiting for {', '.join(self.names[c] for c in sorted(pending))}")
                announced = set(pending)
            time.sleep(self.poll_s)

    def _update_spec(self, work: PhaseWork):
        """(spec, limits) of the phase's updates: exactly `work.upload_layout` (the upload keys themselves, or with a
        codec its coded groups), and size limits from that layout's payload bytes."""
        layout = work.upload_layout
        if layout is None:
            layout = {k: (tuple(self.template[k].shape), self.template[k].dtype) for k in work.upload_keys}
        spec = {n: (dtype, tuple(shape)) for n, (shape, dtype) in layout.items()}
        return spec, limits_for(layout)

    def _read_update(self, c: int, work: PhaseWork, wd: str, spec, limits: Limits) -> Reply | None:
        name, r, p = self.names[c], work.round, work.phase_index

        def check(m) -> None:
            self.st.check_samples(name, m.body.get("samples"))
            try:
                why = unusable_values(decoded_for_screening(work.decode_upload, m.tensors))
            except Unusable as e:
                raise Rejected(str(e)) from None
            if why is not None:
                raise Rejected(why)

        msg = self._take(name, r, self.layout.update_path(name, r, p),
                         {"federation": self.st.federation, "kind": "update", "sender": name, "round": r, "phase": p,
                          "base": wd}, spec, check=check, limits=limits)
        if msg is None:
            return None
        samples = msg.body["samples"]
        metrics = msg.body.get("metrics") if isinstance(msg.body.get("metrics"), dict) else {}
        metrics = {k: float(v) for k, v in metrics.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
        seconds = msg.body.get("seconds")
        seconds = float(seconds) if isinstance(seconds, (int, float)) and not isinstance(seconds, bool) else 0.0
        # the tensors view the buffer the file was read into (memory of this process, not a mapping of the file), so
        # they stay valid whatever happens to the file later; no copy needed (12.8 MB per paper-size update)
        return Reply(c, samples, dict(msg.tensors), seconds, metrics)

    def _sweep(self, r: int, p: int | None) -> None:
        """Quarantine what has no business in the drop: files in unenrolled clients' folders, and files in enrolled
        outboxes that are not an update for a phase up to the current one (late updates of closed phases stay where
        they are: they are never read again, and `modfl drop status` lists them as late)."""
        def put_aside(f: Path, reason: str) -> None:
            # said as it happens, like a rejected update: the operator sees every file the server moves (and, once,
            # the same bytes turning up again, which it leaves in place)
            if self.book.known(f) is None:
                self.book.put(f, reason, say=f"quarantined {f.relative_to(self.layout.root).as_posix()}: {reason}")

        for name in self.layout.listed_clients():
            if name not in self.st.clients:
                for f in list(scan(self.layout.client_dir(name))) + list(scan(self.layout.outbox(name))):
                    put_aside(f, f"client {name!r} is not enrolled in federation {self.st.federation}")
                continue
            for f in scan(self.layout.outbox(name)):
                if not _is_outbox_name(f.name, r):
                    put_aside(f, "not an update file for a phase of this federation (expected "
                                 "rNNNN-pK.update.safetensors or rNNNN.model.safetensors)")

    def broadcast(self, clients: Sequence[int], tensors: Mapping[str, torch.Tensor]) -> None:
        assert self._phase is not None
        r, p, name, wd, planned = self._phase
        # every client the work named, not only those who answered: an absent client that catches up later applies the
        # broadcast and so starts the next phase from the global model, not from its own stale one (the ledger still
        # counts the bytes of the participants only)
        body = {"clients": [self.names[c] for c in planned], "participants": [self.names[c] for c in clients]}
        data = pack("broadcast", dict(tensors), self._fields(r, p, name, wd, body), self.st.key)
        self._sync_kept()
        self._publish_once(self.layout.broadcast_path(r, p), data)

    def absent(self) -> tuple[int, ...]:
        return self._absent

    def client_models(self, round: int) -> dict[int, dict[str, torch.Tensor]]:
        """Every client's own model after `round`, for a strategy that evaluates clients' models (iso).

        The server publishes a signed request (`rounds/rNNNN/evaluate.safetensors`, every client named) and each robot
        answers with its whole local state, signed and bound to the request's digest
        (`clients/<cid>/outbox/rNNNN.model.safetensors`). It waits for all of them (no deadline: an evaluation of some
        of the clients' models would be another statistic than the memory run's). These bytes are evaluation, not
        training traffic: the memory run moves no bytes for it and the ledger does not count them either, so the
        ledger stays the memory run's. Asked once per evaluated round (the answer is kept for the final models)."""
        if self._models is not None and self._models[0] == round:
            return self._models[1]
        r = round
        data = pack("evaluate", {}, self._fields(r, 0, "evaluate", "", {"clients": list(self.names)}), self.st.key)
        path = self.layout.evaluate_path(r)
        self._publish_once(path, data)
        ed = digest(data)
        spec = spec_of(self.template)
        pending = set(range(len(self.names)))
        got: dict[int, dict[str, torch.Tensor]] = {}
        if self.spawn is not None:
            self.spawn([self.names[c] for c in sorted(pending)], r, "evaluation")
        announced: set[int] = set()
        while True:
            for c in sorted(pending):
                name = self.names[c]
                msg = self._take(name, r, self.layout.model_path(name, r),
                                 {"federation": self.st.federation, "kind": "model", "sender": name, "round": r,
                                  "phase": 0, "base": ed}, spec)
                if msg is not None:
                    pending.discard(c)
                    got[c] = dict(msg.tensors)
            self._sweep(r, None)
            if not pending:
                self._sync_kept()
                self._models = (r, got)
                return got
            if self.once:
                raise DropPending(r, None, [self.names[c] for c in sorted(pending)])
            if announced != pending:
                self.log(f"round {r} evaluation: waiting for the models of "
                         f"{', '.join(self.names[c] for c in sorted(pending))}")
                announced = set(pending)
            time.sleep(self.poll_s)

    def close(self) -> None:
        # the run is over and its last round checkpointed: nothing will be replayed
        self._prune_accepted(None)


def _is_outbox_name(fname: str, r: int) -> bool:
    """An update or model file name for a round up to the next one (a fast robot may already have answered r+1)."""
    import re
    m = re.fullmatch(r"r(\d{4,})(?:-p\d+\.update|\.model)\.safetensors", fname)
    return bool(m) and int(m.group(1)) <= r + 1
