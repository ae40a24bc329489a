"""The generic modfl ClientApp: one `ClientNode` per Flower node, whatever the model plugin and strategy.

A node learns the federation's resolved config from the server's hello (and keeps it in `context.state`), builds its
`ClientNode` from it with `modfl.core.nodes.build_node` (its partition from `node_config["partition-id"]`, or its
own data from `node_config["data-root"]`), and from then on answers the server's messages: apply pending broadcasts,
train a phase and reply with the update, hand over or restore its local state (checkpoints and resume).

The local state lives in `context.state` (Flower carries it from message to message, in simulation and in
deployment) and, when `node_config["state-dir"]` names a directory, also on disk, so a restarted SuperNode continues
from its own state. It is the node's whole state (`ClientNode.saved_state`): the model's tensors and, with codecs, the
mirror of the server's model and the error-feedback residuals (`codec/...`). Building a node (model, task, data) is slow, so a process keeps the nodes it built; their tensors are
replaced from `context.state` on every message, so which process serves a node never changes what it computes.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch

from modfl.engines.flower import require_flower

require_flower()

from flwr.app import ConfigRecord, Context, Message, RecordDict  # noqa: E402
from flwr.clientapp import ClientApp  # noqa: E402

from modfl.core.atomic import atomic_write_text  # noqa: E402
from modfl.core.nodes import ClientData, build_node  # noqa: E402
from modfl.core.rundir import load_tensors, save_tensors  # noqa: E402
from modfl.core.threads import apply_threads  # noqa: E402
from modfl.core.transport import ClientNode  # noqa: E402
from modfl.engines.flower import wire  # noqa: E402
from modfl.errors import UserError  # noqa: E402

STATE_KEY = "modfl-state"
CONFIG_KEY = "modfl-config"
STATE_FILE = "flower_client_state.safetensors"
BEFORE_FILE = "flower_client_state.before.safetensors"  # the state before the last message answered
ANSWERED_KEY = "modfl-answered"     # context.state: the id of the last message the node answered
CONFIG_FILE = "flower_client_config.json"       # the hello's config (JSON), for a restarted SuperNode

# (config hash, partition id, data root, device) -> (node, its initial state); one process may serve several nodes
_NODES: dict[tuple, tuple[ClientNode, dict[str, torch.Tensor]]] = {}


def config_hash(config_json: str) -> str:
    return hashlib.sha256(config_json.encode("utf-8")).hexdigest()[:16]


def _node_config(context: Context) -> tuple[int, int | None, str | None, str | None, str | None]:
    nc = context.node_config
    if "partition-id" not in nc:
        raise UserError("this SuperNode has no partition-id in its node config; start it with "
                        "--node-config 'partition-id=I ...' (docs/flower.md)")
    num = nc.get("num-partitions")
    return (int(nc["partition-id"]), None if num is None else int(num), nc.get("data-root") or None,
            nc.get("state-dir") or None, nc.get("device") or None)


def _config(rec: ConfigRecord, context: Context, state_dir: str | None) -> tuple[dict, str]:
    """The federation's config: from this message (the hello), from what the node kept of it, or - a restarted
    SuperNode, which the server does not greet again - from its state directory."""
    cpath = Path(state_dir) / CONFIG_FILE if state_dir else None
    if "config" in rec:
        text = str(rec["config"])
        context.state[CONFIG_KEY] = ConfigRecord({"config": text})
        if cpath is not None and not (cpath.exists() and cpath.read_text(encoding="utf-8") == text):
            cpath.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(cpath, text)
    elif CONFIG_KEY in context.state:
        text = str(context.state[CONFIG_KEY]["config"])
    elif cpath is not None and cpath.exists():
        text = cpath.read_text(encoding="utf-8")
        context.state[CONFIG_KEY] = ConfigRecord({"config": text})
    else:
        raise UserError("this node was never sent the federation's config (the server sends it in its hello); "
                        "is the ServerApp a modfl one?")
    h = config_hash(text)
    if rec["config-hash"] != h:
        raise UserError(f"message for federation config {rec['config-hash']}, but this node holds config {h}")
    return json.loads(text), h


def _node(rec: ConfigRecord, context: Context) -> tuple[ClientNode, str, Path | None, dict]:
    pid, num, root, state_dir, device = _node_config(context)
    config, h = _config(rec, context, state_dir)
    n = int(config["run"]["clients"])
    if not 0 <= pid < n:
        raise UserError(f"partition-id {pid} is outside this federation's clients 0..{n - 1}")
    if root is None and num is not None and num != n:
        raise UserError(f"node config says num-partitions={num}, but the federation has {n} clients")
    device = device or config["run"]["device"]
    key = (h, pid, root, device)
    if key not in _NODES:
        # the modfl client id is the partition id (it seeds the client's local updates), whatever data it holds
        node = build_node(config, ClientData(root=root) if root else ClientData(shard=(pid, n)), device,
                          client_id=pid)
        _NODES[key] = (node, {k: v.clone() for k, v in node.saved_state().items()})
    node, initial = _NODES[key]
    spath = Path(state_dir) / STATE_FILE if state_dir else None
    return node, h, spath, initial


def _load(path: Path | None, h: str) -> tuple[dict, dict] | None:
    """A state file's tensors and metadata, if it is there and this federation's."""
    if path is None or not path.exists():
        return None
    tensors, meta = load_tensors(path)
    return (tensors, meta) if meta.get("config_hash") == h else None


def _start_state(mid: str | None, context: Context, spath: Path | None, h: str, initial) -> tuple[dict, bool]:
    """The state the node answers message `mid` from, and whether it answered `mid` already. A message comes again
    when its reply never reached the SuperLink (the node was killed after it had saved its new state, or the reply got
    lost); the node then answers it from the state it had before it (its state dir keeps that one), so its reply and
    new state are the first time's - with codecs, the mirror and the residuals do not move twice."""
    before = spath.with_name(BEFORE_FILE) if spath is not None else None
    if STATE_KEY in context.state:
        state = wire.from_record(context.state[STATE_KEY])
        answered = str(context.state[ANSWERED_KEY]["id"]) if ANSWERED_KEY in context.state else None
    else:
        # a restarted SuperNode: its own state from disk; only the state before a message when it was killed
        # between setting that one aside and writing the new one (it had not answered that message yet)
        disk = _load(spath, h) or _load(before, h)
        state, answered = (disk[0], disk[1].get("answered")) if disk is not None else (initial, None)
    if mid is not None and mid == answered:
        prev = _load(before, h)
        if prev is not None:
            return prev[0], True
    return state, False


def _keep(node: ClientNode, context: Context, spath: Path | None, h: str, mid: str | None, again: bool) -> None:
    """The node's whole state after answering `mid`: in context.state and in its state dir (the state before the
    message set aside first, unless this was the message again)."""
    saved = node.saved_state()
    context.state[STATE_KEY] = wire.to_record(saved)
    if mid is not None:
        context.state[ANSWERED_KEY] = ConfigRecord({"id": mid})
    if spath is None:
        return
    if mid is not None and not again and spath.exists():
        os.replace(spath, spath.with_name(BEFORE_FILE))
    meta = {"config_hash": h, "client": str(node.client_id), "format": "modfl-flower-client-state-1"}
    if mid is not None:
        meta["answered"] = mid
    save_tensors(spath, saved, meta)


def _restore(node: ClientNode, saved) -> None:
    """Set the node to a saved whole state (`ClientNode.saved_state`): its model and, with codecs, the mirror of the
    server's model and the error-feedback residuals - those the saved state holds and no others."""
    if node.coding is not None:
        node.coding.residual.clear()
    node.load_saved_state(saved)


def handle(kind: str, content: RecordDict, context: Context) -> RecordDict:
    """Answer one server message (the part of the ClientApp that needs no Flower runtime; tests call it directly)."""
    if kind not in wire.KINDS:
        raise UserError(f"unknown modfl message type {kind!r}")
    rec = content["modfl"]
    if "threads" in rec:
        # the run's thread count, before the node computes anything: float32 sums depend on it
        apply_threads(int(rec["threads"]))
    node, h, spath, initial = _node(rec, context)
    mid = str(rec["msg-id"]) if "msg-id" in rec else None
    start, again = _start_state(mid, context, spath, h, initial)
    _restore(node, start)
    for b in wire.broadcasts_of(content):
        node.receive(b)
    if kind == wire.HELLO:
        out = RecordDict({"modfl": ConfigRecord({"partition-id": node.client_id, "num-samples": node.num_samples})})
    elif kind == wire.TRAIN:
        down = wire.from_record(content["download"]) if "download" in content else {}
        out = wire.reply_content(node.work(wire.parse_work(rec, down, node.client_id)))
    elif kind == wire.STATE:
        out = RecordDict({"state": wire.to_record(node.saved_state())})
    else:
        if kind == wire.RESTORE:
            _restore(node, wire.from_record(content["state"]))
        out = RecordDict({"modfl": ConfigRecord({"partition-id": node.client_id})})
    # the whole state: with codecs the mirror and residuals too, so a restarted SuperNode sends what it would have
    _keep(node, context, spath, h, mid, again)
    return out


app = ClientApp()


def _answer(kind: str):
    def fn(msg: Message, context: Context) -> Message:
        return Message(handle(kind, msg.content, context), reply_to=msg)
    return fn


app.train()(_answer(wire.TRAIN))
for _kind in (wire.HELLO, wire.STATE, wire.RESTORE, wire.APPLY):
    app.query(_kind.split(".", 1)[1])(_answer(_kind))
