"""The client side of a file-drop federation: one idempotent step of a robot (docs/filedrop.md, "Rounds").

A step reads the server's signed configuration, builds the client node (`ClientNode`: the robot's own data, the model
plugin, its local state), then walks the published phases in order: for a work file that names it, it applies the
download, trains and publishes its signed update; for a broadcast that names it, it applies the tensors. It never trains
on anything the server did not sign. The local state (the model's tensors, with codecs the mirror of the server's model
and the error-feedback residuals, and which phase events were handled) is one safetensors file written atomically after
each event, so a kill at any point resumes exactly: an event is either handled and recorded, or redone (training is
deterministic, so a redone update has the same bytes).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import torch

from modfl.core.coding import split_codec_state
from modfl.core.nodes import ClientData, build_node  # noqa: F401  (ClientData: part of this module's API)
from modfl.core.rundir import load_tensors, save_tensors
from modfl.core.transport import ClientNode, PhaseWork
from modfl.errors import TrainingDiverged, UserError
from modfl.transports.filedrop.enrolment import Bundle, read_bundle
from modfl.transports.filedrop.layout import DropLayout
from modfl.transports.filedrop.faults import Backoff, transient_os_error
from modfl.transports.filedrop.message import (Incomplete, Rejected, digest, non_finite, open_message, pack, peek,
                                               publish, too_large_to_average)
from modfl.transports.filedrop.names import SERVER
from modfl.transports.filedrop.server import read_config

STATE_FILE = "client_state.safetensors"
_EVAL = 1 << 30          # sorts a round's evaluation request after all of its phases
_PHASE_DIR = re.compile(r"^p(\d+)$")
_ROUND_DIR = re.compile(r"^r(\d{4,})$")



# what a robot whose training diverged tells its operator to do next
_DIVERGED_NEXT = ("Look at the federation's last accepted updates; the phase can close without this robot (modfl drop "
                  "serve --deadline S --quorum Q), and its next step then catches up")

def parse_shard(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)/(\d+)", text.strip())
    if not m or not 0 <= int(m.group(1)) < int(m.group(2)):
        raise UserError(f"--shard {text!r}: give I/N with 0 <= I < N (this client's partition of the task data)")
    return int(m.group(1)), int(m.group(2))


def _events(layout: DropLayout):
    """(round, phase) of every published phase folder, in order."""
    if not layout.rounds_dir.is_dir():
        return []
    out = []
    for rd in layout.rounds_dir.iterdir():
        m = _ROUND_DIR.match(rd.name)
        if not m or not rd.is_dir():
            continue
        for pd in rd.iterdir():
            mp = _PHASE_DIR.match(pd.name)
            if mp and pd.is_dir():
                out.append((int(m.group(1)), int(mp.group(1))))
    return sorted(out)


def client_step(bundle_dir: Path, drop: Path, state_dir: Path, data: ClientData, device: str = "cpu",
                log=print) -> dict[str, Any]:
    """Handle every published event not handled yet; returns what was done (and what it waits for)."""
    bundle: Bundle = read_bundle(bundle_dir)
    layout = DropLayout(drop)
    config, names = read_config(layout, bundle.federation, bundle.server_key)
    if bundle.client not in names:
        raise UserError(f"client {bundle.client!r} is not in federation {bundle.federation}'s client list")
    step = _Step(bundle, layout, config, Path(state_dir), data, device, log)
    events = _client_events(layout)
    for r, p in events:
        if p == _EVAL:
            if not step.evaluation(r, (r, p) == events[-1]):
                break
            continue
        tag = f"r{r:04d}-p{p}"
        if f"{tag}:work" not in step.handled and not step.work(r, p, tag):
            break
        if f"{tag}:broadcast" not in step.handled and not step.broadcast(r, p, tag):
            break
    return step.report


class _Step:
    """One step of a client: its bundle and drop, the events it has handled (kept in the state file with the model's
    tensors), the report, and the client node, built only when an event needs it."""

    def __init__(self, bundle: Bundle, layout: DropLayout, config: dict, state_dir: Path, data: ClientData,
                 device: str, log):
        self.bundle, self.layout, self.config, self.data, self.device, self.log = (bundle, layout, config, data,
                                                                                  device, log)
        self.me, self.fed = bundle.client, bundle.federation
        self.state_dir = state_dir
        state_dir.mkdir(parents=True, exist_ok=True)
        self.spath = state_dir / STATE_FILE
        self.done: list[str] = []
        self.saved: dict | None = None
        if self.spath.exists():
            self.saved, meta = load_tensors(self.spath)
            if meta.get("federation") != bundle.federation or meta.get("client") != bundle.client:
                raise UserError(f"{self.spath}: the state of another federation or client; use a state directory per "
                                "client and federation")
            self.done = json.loads(meta.get("done", "[]"))
        self.handled = set(self.done)
        self._node: ClientNode | None = None
        self.report: dict[str, Any] = {"client": bundle.client, "trained": [], "applied": [], "skipped": [],
                                       "models": [], "waiting": None}

    def node(self) -> ClientNode:
        # built only when an event needs it: a step with nothing new (the usual --watch poll) reads no data and
        # builds no model
        if self._node is None:
            node = build_node(self.config, self.data, self.device)
            if self.saved is not None:
                node.load_saved_state(self.saved)      # the model and, with codecs, the mirror and residuals
            if node.num_samples > self.bundle.samples:
                raise UserError(f"this client holds {node.num_samples} samples but enrolled with "
                                f"{self.bundle.samples}; the server would refuse its updates (re-enrol with the right "
                                "--samples)")
            self._node = node
        return self._node

    def current_state(self) -> dict[str, torch.Tensor]:
        """The robot's whole state (what the state file keeps): the model's tensors and, with codecs, the mirror of
        the server's model and the error-feedback residuals (`codec/...`). What the state file holds unless this step
        changed it: answering an evaluation request needs no model build."""
        return self.node().saved_state() if self._node is not None or self.saved is None else self.saved

    def model_state(self) -> dict[str, torch.Tensor]:
        """The model's tensors only (what an evaluation request gets; codec state never leaves the robot)."""
        return split_codec_state(self.current_state())[0]

    def mark(self, event: str) -> None:
        """Record `event` as handled, in the state file with the current tensors."""
        self.done.append(event)
        self.handled.add(event)
        save_tensors(self.spath, self.current_state(), {"federation": self.fed, "client": self.me,
                                                        "done": json.dumps(self.done),
                                                        "format": "modfl-drop-client-state-1"})

    def sent_path(self, tag: str) -> Path:
        return self.state_dir / "sent" / f"{tag}.update.safetensors"

    def evaluation(self, r: int, last: bool) -> bool:
        """Answer round r's evaluation request (see `_answer_evaluation`); False: wait."""
        event = f"r{r:04d}:evaluate"
        if not _answer_evaluation(self.layout, self.bundle, r, event in self.handled, last, self.model_state,
                                  self.report, self.log):
            return False
        if event not in self.handled:
            self.mark(event)
        return True

    def work(self, r: int, p: int, tag: str) -> bool:
        """Handle the work file of phase (r, p): train and publish the update, or catch up; False: wait."""
        wpath = self.layout.work_path(r, p)
        try:
            work = open_message(wpath, self.bundle.server_key, {"federation": self.fed, "kind": "work",
                                                                "sender": SERVER, "round": r, "phase": p,
                                                                "base": None})
        except Incomplete:
            self.report["waiting"] = f"work of round {r} phase {p} (still syncing)"
            return False
        except Rejected as e:
            # never train on what the server did not sign; the server (or an operator) must fix the drop
            raise UserError(f"{wpath}: refused ({e.reason}); not training on it") from None
        named = self.me in work.body["clients"]
        if named and _closed(self.layout, self.bundle, r, p):
            # the phase closed without this client (it was offline past the deadline): an update now would be
            # ignored, so do not spend the robot's time on it; the download still matters (later phases build on
            # it, e.g. the partial phase's w^(r+1/2)), and the broadcast applied next brings the client back in step
            self.node().receive({k: v.clone() for k, v in work.tensors.items()})
            self.report["skipped"].append(tag)
            self.log(f"{self.me}: round {r} phase {p} closed without this client; caught up without training")
        elif named:
            self.train(r, p, tag, work)
        self.mark(f"{tag}:work")
        return True

    def train(self, r: int, p: int, tag: str, work) -> None:
        """Train on the work and publish the signed update (the one kept from a killed step, if any)."""
        body = work.body
        w = PhaseWork(r, p, work.phase_name, (self.node().client_id,), {k: v.clone() for k, v in work.tensors.items()},
                      tuple(body["train_modules"]), None if body["train_keys"] is None else tuple(body["train_keys"]),
                      tuple(body["upload_keys"]), int(body["local_epochs"]), bool(body["upload_values"]))
        # always train: the client's own state must advance as training leaves it (what the broadcast does
        # not overwrite stays local), also when this is a redo after a kill
        sent = self.sent_path(tag)
        try:
            reply = self.node().work(w)
        except TrainingDiverged as e:       # a NaN/Inf loss: the update would not be finite either
            sent.unlink(missing_ok=True)
            raise UserError(f"{self.me}: round {r} phase {p}: the trained update is not finite ({e}); "
                            f"not publishing it. {_DIVERGED_NEXT}") from None
        self.refuse_unusable(r, p, reply.update, sent)
        upd = _kept_update(sent, work.digest)
        if upd is None:
            metrics = {k: float(v) for k, v in reply.metrics.items() if v == v}
            upd = pack("update", reply.update, {"federation": self.fed, "round": r, "phase": p,
                                                "phase_name": work.phase_name, "sender": self.me, "base": work.digest,
                                                "body": {"samples": reply.num_samples, "seconds": reply.seconds,
                                                         "metrics": metrics}},
                       self.bundle.key)
            # keep a copy: until the phase closes, a lost or quarantined upload is published again
            sent.parent.mkdir(parents=True, exist_ok=True)
            publish(sent, upd)
        _publish_update(self.layout, self.me, r, p, upd)
        self.report["trained"].append(tag)
        self.log(f"{self.me}: trained round {r} phase {p} ({work.phase_name}), update published")

    def refuse_unusable(self, r: int, p: int, update, sent: Path) -> None:
        """Stop the step (one line, exit 2) when the trained update holds NaN or Inf, or values too large to average:
        the server would quarantine it, and a re-sent copy again at every poll. Checked before anything is signed, kept
        or recorded, so a step run again trains to the same values and stops at the same place."""
        bad = non_finite(update)
        what = "is not finite (tensor {!r} has NaN or Inf" if bad is not None else \
            "has values too large to average (tensor {!r}"
        bad = bad if bad is not None else too_large_to_average(update)
        if bad is None:
            return
        sent.unlink(missing_ok=True)
        raise UserError(f"{self.me}: round {r} phase {p}: the trained update {what.format(bad)}: training diverged, "
                        f"most likely from the model the server sent); not publishing it. {_DIVERGED_NEXT}")

    def broadcast(self, r: int, p: int, tag: str) -> bool:
        """Apply the broadcast that closes phase (r, p) if it names this client; False: wait (the update is
        published again if the drop lost it)."""
        bpath = self.layout.broadcast_path(r, p)
        try:
            bc = open_message(bpath, self.bundle.server_key, {"federation": self.fed, "kind": "broadcast",
                                                              "sender": SERVER, "round": r, "phase": p, "base": None})
        except Incomplete:
            self.republish(r, p, tag)
            self.report["waiting"] = f"the end of round {r} phase {p}"
            return False
        except Rejected as e:
            raise UserError(f"{bpath}: refused ({e.reason}); not applying it") from None
        if self.me in bc.body["clients"]:
            self.node().receive({k: v.clone() for k, v in bc.tensors.items()})
            self.report["applied"].append(tag)
        self.mark(f"{tag}:broadcast")
        self.sent_path(tag).unlink(missing_ok=True)
        return True

    def republish(self, r: int, p: int, tag: str) -> None:
        """Publish the kept update again where the drop lacks exactly it (lost by the sync, deleted, quarantined because
        it arrived damaged), once it still verifies as this client's: a copy the server would refuse anyway (written by
        an older modfl, say, with non-finite values) is removed and the step stops, instead of sending it every poll."""
        sent = self.sent_path(tag)
        if not sent.exists():
            return
        data = sent.read_bytes()
        upath = self.layout.update_path(self.me, r, p)
        if upath.exists() and upath.read_bytes() == data:
            return
        try:
            open_message(sent, self.bundle.public_key, {"federation": self.fed, "kind": "update", "sender": self.me,
                                                        "round": r, "phase": p, "base": None})
        except (Incomplete, Rejected) as e:
            sent.unlink(missing_ok=True)
            raise UserError(f"{sent}: this robot's kept update for round {r} phase {p} is refused "
                            f"({e.reason if isinstance(e, Rejected) else e}); removed it, not publishing it again")
        if _publish_update(self.layout, self.me, r, p, data):
            self.log(f"{self.me}: published round {r} phase {p}'s update again (it was missing from the drop)")


def _client_events(layout: DropLayout) -> list[tuple[int, int]]:
    """The published phases and, after each round's phases, its evaluation request (phase _EVAL), in order."""
    events = _events(layout)
    rounds = {r for r, _ in events}
    events += [(r, _EVAL) for r in rounds if os.path.lexists(layout.evaluate_path(r))]
    return sorted(events)


def _answer_evaluation(layout: DropLayout, bundle: Bundle, r: int, handled: bool, last: bool, state, report,
                       log) -> bool:
    """Publish this client's own model for the server's evaluation of round `r` (iso evaluates every client's model).

    The model is the client's state right after round r (the server publishes round r+1 only after it has every
    model). It is packed again whenever this request is the latest event, and published if the outbox lacks exactly
    those bytes, so a model lost by the sync is sent again; packing is deterministic and the state has not changed
    since, so a re-send is byte-identical. False: wait (the request is still syncing)."""
    if handled and not last:
        return True
    epath = layout.evaluate_path(r)
    try:
        req = open_message(epath, bundle.server_key, {"federation": bundle.federation, "kind": "evaluate",
                                                      "sender": SERVER, "round": r, "phase": 0, "base": None})
    except Incomplete:
        report["waiting"] = f"the evaluation request of round {r} (still syncing)"
        return False
    except Rejected as e:
        raise UserError(f"{epath}: refused ({e.reason}); not answering it") from None
    if bundle.client not in req.body.get("clients", []):
        return True
    data = pack("model", state(), {"federation": bundle.federation, "round": r, "phase": 0, "phase_name": "evaluate",
                                   "sender": bundle.client, "base": req.digest, "body": {}}, bundle.key)
    path = layout.model_path(bundle.client, r)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not (path.exists() and path.read_bytes() == data):
        publish(path, data)
        report["models"].append(f"r{r:04d}")
        log(f"{bundle.client}: " + ("sent its model again for" if handled else "sent its model for")
            + f" the evaluation of round {r}")
    if last:
        report["waiting"] = f"the server's evaluation of round {r}"
    return True


def _kept_update(sent: Path, work_digest: str) -> bytes | None:
    """The update this client already signed for this work, if a kill interrupted the step after it was kept.

    A redo trains to the same tensors, but its body records other timings, so packing again would give a second,
    different signed update for the same phase; the server may already have read the first. Sending the kept bytes
    makes a redo byte-identical. A kept file bound to other work (a reused state directory) is ignored."""
    try:
        data = sent.read_bytes()
    except FileNotFoundError:
        return None
    try:
        return data if peek(sent).get("base") == work_digest else None
    except (Incomplete, Rejected):
        return None


def _closed(layout: DropLayout, bundle: Bundle, r: int, p: int) -> bool:
    """Whether the server has closed phase (r, p): its signed broadcast is there (a damaged one is refused later)."""
    try:
        open_message(layout.broadcast_path(r, p), bundle.server_key,
                     {"federation": bundle.federation, "kind": "broadcast", "sender": SERVER, "round": r, "phase": p,
                      "base": None})
    except (Incomplete, Rejected):
        return False
    return True


def _publish_update(layout: DropLayout, me: str, r: int, p: int, data: bytes) -> bool:
    """Publish (or re-publish) this client's update unless the drop already holds exactly it; True if written."""
    upath = layout.update_path(me, r, p)
    upath.parent.mkdir(parents=True, exist_ok=True)
    if upath.exists() and upath.read_bytes() == data:
        return False
    publish(upath, data)
    return True


def watch(bundle_dir: Path, drop: Path, state_dir: Path, data: ClientData, device: str = "cpu",
          poll_s: float = 10.0, log=print, backoff: Backoff | None = None) -> None:
    """Run a step every `poll_s` seconds (at once again after a step that did something). A transient I/O error (a
    full disk, a read-only folder for a while: `faults.TRANSIENT_ERRNOS`) is waited out with `backoff`, one line per
    retry: the step is idempotent and resumes from the state file, so what was saved is kept. Any other error ends
    the loop (a user error in one line, exit 2)."""
    backoff = backoff or Backoff(log)
    said = None
    while True:
        try:
            report = client_step(bundle_dir, drop, state_dir, data, device, log)
        except Incomplete as e:
            # the federation's configuration has not reached this robot yet: normal for a robot started first
            if str(e) != said:
                log(f"waiting: {e}")
                said = str(e)
            backoff.sleep(poll_s)
            continue
        except OSError as e:
            if transient_os_error(e) is None:
                raise
            backoff.wait(e, f"{bundle_dir}: the step could not write")
            continue
        backoff.reset()
        if not report["trained"] and not report["applied"] and not report["skipped"]:
            backoff.sleep(poll_s)
