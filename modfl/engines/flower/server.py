"""The server side of modfl on Flower: a modfl `Transport` whose messages travel through a Flower `Grid`.

The federation loop (strategy, accumulator, ledger, evaluation, checkpoints) runs unchanged; this class only turns each
`PhaseWork` into one Message per participant (its own ConfigRecord and the download tensors) and the replies back into
`Reply`s. It first greets every node (`query.hello`): the hello carries the resolved config the nodes build their
`ClientNode` from, and the replies map each modfl client id (the node's `partition-id`) to its Flower node id, which
Flower draws at random.

Broadcasts ride on the next message to each client (as `broadcast-<i>` records, applied in order before anything else),
which spares a round trip per phase; the ledger still counts them where the loop counts them, and `close()` delivers
any still pending, so every byte the ledger counts is sent exactly once. `flower_messages.csv` in the run directory
logs every record sent or received: its tensor payload (what the ledger counts) and Flower's own `count_bytes()`.
"""

from __future__ import annotations

import csv
import io
import json
import secrets
import time
from pathlib import Path
from typing import Iterator, Mapping, Sequence

import torch

from modfl.engines.flower import require_flower

require_flower()

from flwr.app import Message  # noqa: E402
from flwr.serverapp import Grid  # noqa: E402

from modfl.core.atomic import atomic_write_text  # noqa: E402
from modfl.core.closing import Closing, Closures  # noqa: E402
from modfl.core.coding import split_codec_state  # noqa: E402
from modfl.core.screening import Unusable, decoded_for_screening, unusable_values  # noqa: E402
from modfl.core.transport import PhaseWork, Reply, Transport  # noqa: E402
from modfl.engines.flower import wire  # noqa: E402
from modfl.engines.flower.client_app import config_hash  # noqa: E402
from modfl.errors import UserError  # noqa: E402

LOG_FILE = "flower_messages.csv"
REPLAYED_FILE = "flower_messages.replayed.csv"   # rows of rounds a resume ran again, moved out of LOG_FILE
CLOSURES_DIR = "flower_closures"      # phases closed at their deadline (core/closing.py), in the run directory
LOG_FIELDS = ("round", "phase_index", "client", "kind", "record", "direction", "tensor_bytes", "record_bytes")


# Flower's error codes for a message that got lost rather than refused (flwr.common.constant.ErrorCode): the node went
# offline (its heartbeat stopped), or the message or its reply expired. Such a message is sent again once its client's
# node is back; any other error reply (the ClientApp raised, crashed or could not load) fails the run in one line.
LOST_CODES = {3: "its message expired", 4: "its reply expired", 5: "its node went offline"}


class FlowerTransport(Transport):
    """`grid`: a Flower Grid (the simulation's InMemoryGrid or a deployment's SuperLink connection).

    `num_clients` nodes must connect within `wait_nodes_s`; `reply_timeout_s` (None: wait forever) bounds a phase and
    fails the run when it passes. `closing` (docs/filedrop.md's deadline and quorum, `core/closing.py`): a phase closes
    at its deadline when a quorum answered, the others absent (their late replies are never read); the closures are
    recorded in `log_dir/flower_closures/`. A node that goes offline in a phase is sent its message again when it is
    back (a restarted SuperNode, with its state-dir, or a new node that says the same partition-id in its hello).
    `threads`: the run's torch thread count, which every node uses (so a node computes what the memory engine does).
    """

    def __init__(self, grid, config: Mapping, num_clients: int, *, log_dir: Path | None = None,
                 wait_nodes_s: float = 120.0, reply_timeout_s: float | None = None, poll_s: float = 0.2,
                 closing: Closing | None = None, threads: int = 0):
        self.grid = grid
        self.config_json = json.dumps(config, sort_keys=True)
        self.hash = config_hash(self.config_json)
        self.n = int(num_clients)
        self.reply_timeout_s = reply_timeout_s
        self.poll_s = poll_s
        self.closing = closing or Closing()
        self.threads = int(threads)
        self.log_path = Path(log_dir) / LOG_FILE if log_dir is not None else None
        self.closures = Closures(Path(log_dir) / CLOSURES_DIR) if log_dir is not None else None
        # per client: broadcasts not delivered yet, as (round, phase index, tensors), oldest first
        self.pending: dict[int, list[tuple[int, int, dict[str, torch.Tensor]]]] = {c: [] for c in range(self.n)}
        self.node_of: dict[int, int] = {}
        self.samples: dict[int, int] = {}
        self._where = (-1, -1)          # round and phase index of the last work, for broadcasts and the log
        self._planned: tuple[int, ...] = ()
        self._absent: tuple[int, ...] = ()
        self._states: dict[int, dict[str, torch.Tensor]] = {}     # the last state each client handed over
        self._closed = False
        self._session, self._count = secrets.token_hex(6), 0      # the messages' ids (`_content`)
        self._connect(wait_nodes_s)

    def enrolled(self) -> dict[int, int]:
        """The sample count each node declared in its hello (its weight, and the most its replies may claim)."""
        return dict(self.samples)

    def absent(self) -> tuple[int, ...]:
        return self._absent

    # -- messages ---------------------------------------------------------------------------------------------------------
    def _log(self, rows: list[tuple], path: Path | None = None) -> None:
        path = path or self.log_path
        if path is None or not rows:
            return
        new = not path.exists()
        cut = not new and not _ends_a_line(path)
        with path.open("a", newline="") as f:
            if cut:
                f.write("\r\n")    # a line a killed process left unfinished stays a line of its own
            w = csv.writer(f)
            if new:
                w.writerow(LOG_FIELDS)
            w.writerows(rows)

    def resumed(self, next_round: int) -> None:
        """The rows of rounds from `next_round` on (a killed ServerApp's, logged after its last checkpoint) move to
        flower_messages.replayed.csv: the log then holds each round's messages once, as the ledger and metrics.jsonl
        do, and what crossed the wire before the kill is kept. Each session's hello and restore rows (round -1)
        stay."""
        if self.log_path is None or not self.log_path.exists():
            return
        with self.log_path.open(newline="") as f:
            # a line a kill cut short is dropped
            rows = [row for row in csv.reader(f) if len(row) == len(LOG_FIELDS) and row[0].lstrip("-").isdigit()]
        self._log([row for row in rows if int(row[0]) >= next_round], self.log_path.with_name(REPLAYED_FILE))
        buf = io.StringIO()
        csv.writer(buf).writerows([LOG_FIELDS, *(row for row in rows if int(row[0]) < next_round)])
        atomic_write_text(self.log_path, buf.getvalue())

    def _rows(self, r: int, pi: int, cid: int, kind: str, direction: str, content, broadcasts=()) -> list[tuple]:
        rows = []
        for name, rec in content.items():
            row_r, row_pi = (broadcasts[int(name.split("-", 1)[1])][:2] if name.startswith("broadcast-")
                             else (r, pi))
            tb = wire.array_record_bytes(rec) if name != "modfl" and name != "metrics" else 0
            rows.append((row_r, row_pi, cid, kind, name, direction, tb, rec.count_bytes()))
        return rows

    def _message(self, content, kind: str, node: int, group: str):
        if isinstance(self.grid, Grid):
            try:
                return Message(content, dst_node_id=node, message_type=kind, group_id=group)
            except RuntimeError:        # no run identity in this process (Flower sets it in its runtimes)
                pass
        return self.grid.create_message(content, kind, node, group)      # also a test's Grid without Flower

    def _push(self, kind: str, contents: Mapping[int, object], r: int, pi: int) -> dict[str, int]:
        """Send one message per client; returns {message id: client}."""
        msgs = [(cid, self._message(content, kind, self.node_of[cid], f"r{r}p{pi}"))
                for cid, content in contents.items()]
        ids = list(self.grid.push_messages([m for _, m in msgs]))
        if len(ids) != len(msgs) or None in ids:
            raise UserError(f"round {r} phase {pi}: the SuperLink refused some {kind} messages (too large for it?); "
                            "see its log")
        self._log([row for cid, _ in msgs for row in self._rows(r, pi, cid, kind, "down", contents[cid],
                                                                 self.pending[cid])])
        return {mid: cid for (cid, _), mid in zip(msgs, ids)}

    def _exchange(self, kind: str, contents: Mapping[int, object], r: int, pi: int,
                  closing: Closing | None = None) -> dict:
        """Send one message per client and collect the replies: {client: reply content}. Every client must answer,
        unless `closing` closes the exchange at its deadline with a quorum (the others are then `self._absent`; for
        anything but training the deadline alone closes it). A client whose message got lost (its node went
        offline) is sent it again once its node is back."""
        if self._closed:
            raise RuntimeError("the flower transport was closed")
        t0 = time.monotonic()
        sent = self._push(kind, contents, r, pi)
        got: dict[int, object] = {}
        lost: dict[int, str] = {}           # client -> why its message was lost (waiting for its node to return)
        announced: set[int] = set()
        self._absent = ()
        while True:
            self._take(sent, got, lost, kind, r, pi)
            pending = sorted(set(contents) - set(got))
            if not pending:
                break
            waited = time.monotonic() - t0
            if closing is not None and (closing.due(waited, len(got)) if kind == wire.TRAIN else
                                        closing.deadline_s is not None and waited >= closing.deadline_s):
                self._absent = tuple(pending)
                break
            if self.reply_timeout_s is not None and waited > self.reply_timeout_s:
                nodes = ", ".join(f"{c} (Flower node {self.node_of[c]}{': ' + lost[c] if c in lost else ''})"
                                  for c in pending)
                raise UserError(f"round {r} phase {pi}: no {kind} reply from client(s) {nodes} after {waited:.1f} s "
                                f"(reply-timeout-s {self.reply_timeout_s:g}); restart their SuperNodes with the same "
                                "state-dir, or give deadline-s and quorum to close phases without them")
            if lost:
                back = self._rejoined(lost)
                if back:
                    sent.update(self._push(kind, {c: contents[c] for c in back}, r, pi))
                    for c in back:
                        del lost[c]
                elif set(lost) != announced:
                    announced = set(lost)
                    print(f"[modfl] round {r} phase {pi}: waiting for client(s) {sorted(lost)} to come back ("
                          + "; ".join(f"{c}: {lost[c]}" for c in sorted(lost)) + ")", flush=True)
            time.sleep(self.poll_s)
        rows = []
        for cid in sorted(got):
            rows += self._rows(r, pi, cid, kind, "up", got[cid])
            self.pending[cid] = []      # delivered with this message
        self._log(rows)
        return got

    def _take(self, sent: dict[str, int], got: dict[int, object], lost: dict[int, str], kind: str, r: int,
              pi: int) -> None:
        """Pull the replies still awaited (`sent`: message id -> client) into `got`, or `lost` (why) for a message
        Flower reports lost; any other error reply fails the run in one line."""
        waiting = [mid for mid, c in sent.items() if c not in got and c not in lost]
        for reply in (self.grid.pull_messages(waiting) if waiting else ()):
            mid = reply.metadata.reply_to_message_id
            cid = sent.get(mid)
            if cid is None or cid in got or cid in lost:
                continue            # a stray or duplicate reply: not one of this exchange's messages
            if reply.has_error():
                why = LOST_CODES.get(int(reply.error.code))
                if why is None:
                    raise UserError(f"client {cid} (Flower node {self.node_of[cid]}) failed on {kind} in round "
                                    f"{r} phase {pi}: {_reason(reply.error.reason)}")
                lost[cid] = why
                # never asked for again: the SuperLink stores its "node unavailable" error as the message's reply
                # and hands it out again, which would mark the client lost anew after it was sent the message
                # again (a restarted SuperNode's answers were skipped, the message resent forever)
                del sent[mid]
                continue
            got[cid] = reply.content

    def _rejoined(self, lost: Mapping[int, str]) -> list[int]:
        """The lost clients whose node is online again: the same Flower node id (a SuperNode restarted with its
        authentication key), or a new node whose hello says the client's partition-id (a new node id)."""
        online = set(self.grid.get_node_ids())
        known = set(self.node_of.values())
        new = sorted(online - known)
        if new:
            for pid, node in self._hello(new, 30.0).items():
                if pid in lost:
                    self.node_of[pid] = node
        return sorted(c for c in lost if self.node_of[c] in online or self.node_of[c] in new)

    def _content(self, kind: str, cid: int, **kw):
        # an id of its own (this ServerApp's session, a count): sent again, the message keeps it, so a node that
        # answered it before its reply was lost answers it from the state it had before it
        self._count += 1
        return wire.server_content(kind, self.hash, broadcasts=[t for _, _, t in self.pending[cid]],
                                   threads=self.threads, msg_id=f"{self._session}-{self._count}", **kw)

    # -- setup ------------------------------------------------------------------------------------------------------------
    def _hello(self, nodes: Sequence[int], timeout_s: float) -> dict[int, int]:
        """Greet `nodes`: each gets the config and says which partition (modfl client) it is; {partition: node}."""
        contents = {node: wire.server_content(wire.HELLO, self.hash, config=json.loads(self.config_json),
                                              threads=self.threads) for node in nodes}
        msgs = {node: self._message(contents[node], wire.HELLO, node, "hello") for node in nodes}
        seen: dict[int, int] = {}
        hello_rows = []
        for reply in self.grid.send_and_receive(list(msgs.values()), timeout=timeout_s):
            node = reply.metadata.src_node_id
            if reply.has_error():
                if int(reply.error.code) in LOST_CODES:
                    continue
                raise UserError(f"Flower node {node} refused the federation: {_reason(reply.error.reason)}")
            rec = reply.content["modfl"]
            pid = int(rec["partition-id"])
            if pid in seen:
                raise UserError(f"Flower nodes {seen[pid]} and {node} both say partition-id={pid}; give every "
                                "SuperNode its own partition-id")
            if not 0 <= pid < self.n:
                raise UserError(f"Flower node {node} says partition-id={pid}, outside this federation's clients "
                                f"0..{self.n - 1}")
            seen[pid] = node
            samples = int(rec["num-samples"])
            if self.samples.setdefault(pid, samples) != samples:
                raise UserError(f"Flower node {node} says partition-id={pid} with {samples} samples, but that client "
                                f"joined with {self.samples[pid]}; a rejoining node must hold the same data")
            hello_rows += self._rows(-1, -1, pid, wire.HELLO, "down", contents[node])
            hello_rows += self._rows(-1, -1, pid, wire.HELLO, "up", reply.content)
        self._log(hello_rows)
        return seen

    def _connect(self, wait_s: float) -> None:
        deadline = time.monotonic() + wait_s
        t0 = time.monotonic()
        while True:
            nodes = sorted(self.grid.get_node_ids())
            if len(nodes) >= self.n:
                break
            if time.monotonic() > deadline:
                raise UserError(f"only {len(nodes)} of {self.n} Flower nodes connected within "
                                f"{time.monotonic() - t0:.0f} s (wait-nodes-s {wait_s:g}); start one SuperNode per "
                                "client (docs/flower.md), or a longer wait-nodes-s")
            time.sleep(self.poll_s)
        seen = self._hello(nodes, max(wait_s, 1.0))
        missing = sorted(set(range(self.n)) - set(seen))
        if missing:
            raise UserError(f"no Flower node holds partition(s) {missing}; start SuperNodes with "
                            f"--node-config 'partition-id=I' for I in 0..{self.n - 1}")
        self.node_of = seen

    # -- the Transport contract ------------------------------------------------------------------------------------------
    def run_phase(self, work: PhaseWork) -> Iterator[Reply]:
        r, pi = work.round, work.phase_index
        if self.closing is not None:
            self.closing.check_reachable(len(work.clients), f"round {r} phase {pi}")
        self._where = (r, pi)
        self._planned = tuple(sorted(work.clients))
        wanted, absent = list(self._planned), ()
        closed = self.closures.participants(r, pi, wanted) if self.closures is not None else None
        if closed is not None:
            # a replay (resume) of a phase that closed at its deadline: the same participants, the same absentees
            wanted, absent = closed
        contents = {cid: self._content(wire.TRAIN, cid, download=work.download, work=work) for cid in wanted}
        got = self._exchange(wire.TRAIN, contents, r, pi, None if closed is not None else self.closing)
        replies, rejected = self._screen(got, work)
        if rejected:
            self._leave_out(r, pi, rejected, replies, replay=closed is not None)
        late = tuple(self._absent)
        if closed is None and (late or rejected):
            if self.closures is not None:
                self.closures.record(r, pi, sorted(replies), sorted(set(late) | set(rejected)),
                                     **({"rejected": {str(c): why for c, why in sorted(rejected.items())}}
                                        if rejected else {}))
            if late:
                print(f"[modfl] round {r} phase {pi}: deadline reached, closing with {len(replies)} of {len(wanted)} "
                      f"(absent: {', '.join(map(str, late))}; their late replies are ignored)", flush=True)
        self._absent = tuple(sorted(set(absent) | set(late) | set(rejected)))
        for cid in sorted(replies):
            yield replies[cid]

    def _screen(self, got: Mapping[int, object], work: PhaseWork) -> tuple[dict[int, Reply], dict[int, str]]:
        """({client: reply} the server can use, {client: why not}): a reply whose update has the wrong layout, does
        not decode, or holds NaN/Inf or values too large to average (core/screening.py) is refused here, before any
        rule sees it, as the file drop quarantines such an update."""
        layout = work.upload_layout
        if layout is None:      # a PhaseWork made without one (a plugin's loop): the upload keys, any shape
            layout = {k: None for k in work.upload_keys}
        replies: dict[int, Reply] = {}
        rejected: dict[int, str] = {}
        for cid in sorted(got):
            try:
                reply = wire.parse_reply(got[cid], cid, layout)
                tensors = decoded_for_screening(work.decode_upload, reply.update)
            except (UserError, Unusable) as e:
                rejected[cid] = str(e)
                continue
            except (KeyError, TypeError) as e:           # a record without its fields (num-examples, ...)
                rejected[cid] = f"malformed reply ({type(e).__name__}: {str(e)[:120]})"
                continue
            enrolled = self.samples.get(cid)
            if enrolled is not None and not 0 < reply.num_samples <= enrolled:
                # its weight is capped by what it enrolled with (the loop refuses it too: here it can be left out)
                rejected[cid] = f"claims {reply.num_samples} samples but enrolled with {enrolled}"
                continue
            why = unusable_values(tensors)
            if why is not None:
                rejected[cid] = why
                continue
            replies[cid] = reply
        return replies, rejected

    def _leave_out(self, r: int, pi: int, rejected: Mapping[int, str], replies: Mapping[int, Reply],
                   replay: bool) -> None:
        """Close the phase without the refused replies when the deployment allows closing without some nodes
        (deadline-s, with the quorum met by the usable ones); otherwise fail the run in one line naming them."""
        who = "; ".join(f"client {c} (Flower node {self.node_of[c]}): {why}" for c, why in sorted(rejected.items()))
        closes = self.closing is not None and self.closing.deadline_s is not None
        need = (self.closing.quorum or 1) if closes else None
        if replay or need is None or len(replies) < need:
            hint = ("give deadline-s and quorum to close phases without such a node" if need is None else
                    f"only {len(replies)} usable replies, quorum {need}")
            raise UserError(f"round {r} phase {pi}: refused the update of {who} ({hint}); check that node's modfl "
                            "version and data")
        print(f"[modfl] round {r} phase {pi}: refused the update of {who}; closing with the {len(replies)} others "
              "(recorded in the closure)", flush=True)

    def broadcast(self, clients: Sequence[int], tensors: Mapping[str, torch.Tensor]) -> None:
        if not tensors:
            return              # nothing to deliver; Flower needs no end-of-phase marker
        # a snapshot: the loop updates the global model in place after this call
        snap = {k: v.detach().to("cpu").clone() for k, v in tensors.items()}
        r, pi = self._where
        # every client the work named, as the file drop does: an absent one applies it with its next message and
        # starts from the global model (the ledger counts the participants' bytes only)
        for cid in sorted(set(clients) | set(self._planned)):
            self.pending[cid].append((r, pi, snap))

    def client_states(self) -> dict[int, dict[str, torch.Tensor]]:
        """Every node's whole state, what a checkpoint keeps: its model and, with codecs, its mirror and residuals.
        With a deadline, a node that does not answer in time keeps the state it last handed over (or restored)."""
        r, pi = self._where
        got = self._exchange(wire.STATE, {c: self._content(wire.STATE, c) for c in range(self.n)}, r, pi,
                             self.closing)
        self._states.update({c: wire.from_record(got[c]["state"]) for c in got})
        self._absent = ()
        return {c: self._states[c] for c in sorted(self._states)}

    def client_models(self, round: int) -> dict[int, dict[str, torch.Tensor]]:
        """Every node's own model (iso's evaluation and final client models): its state without the codec state."""
        return {c: split_codec_state(st)[0] for c, st in self.client_states().items()}

    def load_client_states(self, states: Mapping[int, Mapping[str, torch.Tensor]]) -> None:
        r, pi = self._where
        self._exchange(wire.RESTORE, {c: self._content(wire.RESTORE, c, state=st) for c, st in states.items()},
                       r, pi)
        self._states.update({c: dict(st) for c, st in states.items()})

    def close(self) -> None:
        """Deliver the broadcasts still pending (the last phase's), so the clients end on the server's model."""
        if self._closed:
            return
        waiting = [c for c in range(self.n) if self.pending[c]]
        if waiting:
            r, pi = self._where
            self._exchange(wire.APPLY, {c: self._content(wire.APPLY, c) for c in waiting}, r, pi, self.closing)
        self._closed = True


def _ends_a_line(path: Path) -> bool:
    with path.open("rb") as f:
        f.seek(0, 2)
        if f.tell() == 0:
            return True
        f.seek(-1, 2)
        return f.read(1) == b"\n"


def _reason(text: str) -> str:
    """The last line of a ClientApp's error (Flower sends the exception's type and message, sometimes a traceback)."""
    lines = [ln for ln in str(text).strip().splitlines() if ln.strip()]
    return lines[-1] if lines else "(no reason given)"
