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
import json
import time
from pathlib import Path
from typing import Iterator, Mapping, Sequence

import torch

from modfl.engines.flower import require_flower

require_flower()

from modfl.core.coding import split_codec_state  # noqa: E402
from modfl.core.transport import PhaseWork, Reply, Transport  # noqa: E402
from modfl.engines.flower import wire  # noqa: E402
from modfl.engines.flower.client_app import config_hash  # noqa: E402
from modfl.errors import UserError  # noqa: E402

LOG_FILE = "flower_messages.csv"
LOG_FIELDS = ("round", "phase_index", "client", "kind", "record", "direction", "tensor_bytes", "record_bytes")


class FlowerTransport(Transport):
    """`grid`: a Flower Grid (the simulation's InMemoryGrid or a deployment's SuperLink connection).

    `num_clients` nodes must connect within `wait_nodes_s`; `reply_timeout_s` (None: wait forever) bounds a phase.
    """

    def __init__(self, grid, config: Mapping, num_clients: int, *, log_dir: Path | None = None,
                 wait_nodes_s: float = 120.0, reply_timeout_s: float | None = None, poll_s: float = 0.2):
        self.grid = grid
        self.config_json = json.dumps(config, sort_keys=True)
        self.hash = config_hash(self.config_json)
        self.n = int(num_clients)
        self.reply_timeout_s = reply_timeout_s
        self.log_path = Path(log_dir) / LOG_FILE if log_dir is not None else None
        # per client: broadcasts not delivered yet, as (round, phase index, tensors), oldest first
        self.pending: dict[int, list[tuple[int, int, dict[str, torch.Tensor]]]] = {c: [] for c in range(self.n)}
        self.node_of: dict[int, int] = {}
        self.samples: dict[int, int] = {}
        self._where = (-1, -1)          # round and phase index of the last work, for broadcasts and the log
        self._closed = False
        self._connect(wait_nodes_s, poll_s)

    def enrolled(self) -> dict[int, int]:
        """The sample count each node declared in its hello (its weight, and the most its replies may claim)."""
        return dict(self.samples)

    # -- messages ---------------------------------------------------------------------------------------------------------
    def _log(self, rows: list[tuple]) -> None:
        if self.log_path is None or not rows:
            return
        new = not self.log_path.exists()
        with self.log_path.open("a", newline="") as f:
            w = csv.writer(f)
            if new:
                w.writerow(LOG_FIELDS)
            w.writerows(rows)

    def _rows(self, r: int, pi: int, cid: int, kind: str, direction: str, content, broadcasts=()) -> list[tuple]:
        rows = []
        for name, rec in content.items():
            row_r, row_pi = (broadcasts[int(name.split("-", 1)[1])][:2] if name.startswith("broadcast-")
                             else (r, pi))
            tb = wire.array_record_bytes(rec) if name != "modfl" and name != "metrics" else 0
            rows.append((row_r, row_pi, cid, kind, name, direction, tb, rec.count_bytes()))
        return rows

    def _exchange(self, kind: str, contents: Mapping[int, object], r: int, pi: int) -> dict:
        """Send one message per client, wait for every reply; returns {client: reply content}."""
        if self._closed:
            raise RuntimeError("the flower transport was closed")
        msgs, rows, by_node = [], [], {}
        for cid, content in contents.items():
            node = self.node_of[cid]
            by_node[node] = cid
            msgs.append(self.grid.create_message(content, kind, node, f"r{r}p{pi}"))
            rows += self._rows(r, pi, cid, kind, "down", content, self.pending[cid])
        self._log(rows)
        got: dict[int, object] = {}
        for reply in self.grid.send_and_receive(msgs, timeout=self.reply_timeout_s):
            node = reply.metadata.src_node_id
            cid = by_node.get(node)
            if cid is None or cid in got:
                continue            # a stray or duplicate reply: not one of this exchange's messages
            if reply.has_error():
                raise UserError(f"client {cid} (Flower node {node}) failed on {kind} in round {r} phase {pi}: "
                                f"{_reason(reply.error.reason)}")
            got[cid] = reply.content
        missing = sorted(set(contents) - set(got))
        if missing:
            raise UserError(f"round {r} phase {pi}: no {kind} reply from client(s) {missing} within "
                            f"{self.reply_timeout_s} s")
        rows = []
        for cid in sorted(got):
            rows += self._rows(r, pi, cid, kind, "up", got[cid])
            self.pending[cid] = []      # delivered with this message
        self._log(rows)
        return got

    def _content(self, kind: str, cid: int, **kw):
        return wire.server_content(kind, self.hash, broadcasts=[t for _, _, t in self.pending[cid]], **kw)

    # -- setup ------------------------------------------------------------------------------------------------------------
    def _connect(self, wait_s: float, poll_s: float) -> None:
        deadline = time.monotonic() + wait_s
        while True:
            nodes = sorted(self.grid.get_node_ids())
            if len(nodes) >= self.n:
                break
            if time.monotonic() > deadline:
                raise UserError(f"only {len(nodes)} of {self.n} Flower nodes connected within {wait_s:g} s; start one "
                                "SuperNode per client (docs/flower.md)")
            time.sleep(poll_s)
        # hello: every node gets the config and says which partition (modfl client) it is
        msgs = {node: self.grid.create_message(wire.server_content(wire.HELLO, self.hash,
                                                                   config=json.loads(self.config_json)),
                                               wire.HELLO, node, "hello") for node in nodes}
        seen: dict[int, int] = {}
        hello_rows = []
        for reply in self.grid.send_and_receive(list(msgs.values()), timeout=max(wait_s, 1.0)):
            node = reply.metadata.src_node_id
            if reply.has_error():
                raise UserError(f"Flower node {node} refused the federation: {_reason(reply.error.reason)}")
            rec = reply.content["modfl"]
            pid = int(rec["partition-id"])
            if pid in seen:
                raise UserError(f"Flower nodes {seen[pid]} and {node} both say partition-id={pid}; give every "
                                "SuperNode its own partition-id")
            seen[pid] = node
            self.samples[pid] = int(rec["num-samples"])
            hello_rows += self._rows(-1, -1, pid, wire.HELLO, "down", msgs[node].content)
            hello_rows += self._rows(-1, -1, pid, wire.HELLO, "up", reply.content)
        missing = sorted(set(range(self.n)) - set(seen))
        if missing:
            raise UserError(f"no Flower node holds partition(s) {missing}; start SuperNodes with "
                            f"--node-config 'partition-id=I' for I in 0..{self.n - 1}")
        self.node_of = seen
        self._log(hello_rows)

    # -- the Transport contract ------------------------------------------------------------------------------------------
    def run_phase(self, work: PhaseWork) -> Iterator[Reply]:
        r, pi = work.round, work.phase_index
        self._where = (r, pi)
        contents = {cid: self._content(wire.TRAIN, cid, download=work.download, work=work)
                    for cid in sorted(work.clients)}
        got = self._exchange(wire.TRAIN, contents, r, pi)
        layout = work.upload_layout
        if layout is None:      # a PhaseWork made without one (a plugin's loop): the upload keys, any shape
            layout = {k: None for k in work.upload_keys}
        for cid in sorted(got):
            yield wire.parse_reply(got[cid], cid, layout)

    def broadcast(self, clients: Sequence[int], tensors: Mapping[str, torch.Tensor]) -> None:
        if not tensors:
            return              # nothing to deliver; Flower needs no end-of-phase marker
        # a snapshot: the loop updates the global model in place after this call
        snap = {k: v.detach().to("cpu").clone() for k, v in tensors.items()}
        r, pi = self._where
        for cid in clients:
            self.pending[cid].append((r, pi, snap))

    def client_states(self) -> dict[int, dict[str, torch.Tensor]]:
        """Every node's whole state, what a checkpoint keeps: its model and, with codecs, its mirror and residuals."""
        r, pi = self._where
        got = self._exchange(wire.STATE, {c: self._content(wire.STATE, c) for c in range(self.n)}, r, pi)
        return {c: wire.from_record(got[c]["state"]) for c in sorted(got)}

    def client_models(self, round: int) -> dict[int, dict[str, torch.Tensor]]:
        """Every node's own model (iso's evaluation and final client models): its state without the codec state."""
        return {c: split_codec_state(st)[0] for c, st in self.client_states().items()}

    def load_client_states(self, states: Mapping[int, Mapping[str, torch.Tensor]]) -> None:
        r, pi = self._where
        self._exchange(wire.RESTORE, {c: self._content(wire.RESTORE, c, state=st) for c, st in states.items()},
                       r, pi)

    def close(self) -> None:
        """Deliver the broadcasts still pending (the last phase's), so the clients end on the server's model."""
        if self._closed:
            return
        waiting = [c for c in range(self.n) if self.pending[c]]
        if waiting:
            r, pi = self._where
            self._exchange(wire.APPLY, {c: self._content(wire.APPLY, c) for c in waiting}, r, pi)
        self._closed = True


def _reason(text: str) -> str:
    """The last line of a ClientApp's error (Flower sends the exception's type and message, sometimes a traceback)."""
    lines = [ln for ln in str(text).strip().splitlines() if ln.strip()]
    return lines[-1] if lines else "(no reason given)"
