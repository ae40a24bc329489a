"""The Flower adapter without Ray: wire records, the ClientApp's handler, and whole federations over a fake Grid
(tests/flowerutil.py) that must equal the in-memory engine bitwise, with the same ledger and the message log agreeing
with it byte for byte."""

import csv
from collections import Counter

import pytest
import torch

pytest.importorskip("flwr")

from flwr.app import ConfigRecord, Context, RecordDict  # noqa: E402

from flowerutil import FakeGrid  # noqa: E402
from modfl.core.transport import PhaseWork, Reply  # noqa: E402
from modfl.engines import flower as flower_pkg  # noqa: E402
from modfl.engines.flower import client_app, wire  # noqa: E402
from modfl.engines.flower.server import LOG_FILE, FlowerTransport  # noqa: E402
from modfl.errors import UserError  # noqa: E402
from modfl.session import Assembled, resolve_config, with_transport  # noqa: E402


def _config(strategy="adaptive", clients=4, rounds=3, seed=1, codec=None, down=None, **extra):
    flags = {"strategy": strategy, "model": "toy", "clients": clients, "rounds": rounds, "seed": seed,
             "eval_every": 0, **({"codec": codec} if codec else {}), **({"down_codec": down} if down else {})}
    return resolve_config(flags, {"samples_per_client": 24, **extra}, None)


def _pair(cfg, run_dir=None, grid=None):
    """The same federation on the memory engine and on Flower over a fake grid; both run to the end."""
    mem = Assembled(cfg, None)
    mem.federation.run()
    n = cfg["run"]["clients"]
    # the deployment's remote transport, its link a fake Grid: the nodes' hello gives the sample counts
    fl = Assembled(with_transport(cfg, "flower-deployment"), run_dir, link=grid or FakeGrid(n))
    assert fl.federation.ctx.client_samples == {c: len(mem.task.client_dataset(c)) for c in range(n)}
    fl.federation.run()
    fl.transport.close()
    return mem, fl, fl.transport


def _equal(a, b):
    return a.keys() == b.keys() and all(a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]) for k in a)


def test_work_record_round_trip_keeps_every_field():
    for train_keys, upload in ((None, ("a.weight", "b.bias")), (("a.weight",), ()), ((), ("a.weight",))):
        w = PhaseWork(3, 1, "partial", (2,), {"a.weight": torch.randn(2, 3)}, ("enc", "head"), train_keys, upload,
                      2, upload_values=True)
        back = wire.parse_work(wire.work_config(w, "h"), w.download, 2)
        assert back == PhaseWork(3, 1, "partial", (2,), back.download, ("enc", "head"), train_keys, upload, 2, True)
        assert torch.equal(back.download["a.weight"], w.download["a.weight"])


def test_tensors_cross_as_npy_bytes_bitwise_and_byte_counts_match_the_ledger_rule():
    ts = {"w": torch.randn(5, 7), "h": torch.randn(3).half(), "n": torch.tensor(7, dtype=torch.int64),
          "nan": torch.tensor([float("nan"), float("inf")])}
    rec = wire.to_record(ts)
    back = wire.from_record(rec)
    assert list(back) == list(ts)
    assert all(back[k].dtype == ts[k].dtype and back[k].shape == ts[k].shape for k in ts)
    assert all(torch.equal(back[k], ts[k]) for k in ("w", "h", "n"))
    assert torch.isnan(back["nan"][0]) and torch.isinf(back["nan"][1])
    assert wire.array_record_bytes(rec) == wire.tensor_bytes(ts) == 5 * 7 * 4 + 3 * 2 + 8 + 2 * 4
    # Flower's own count adds the .npy header and key of every tensor
    assert rec.count_bytes() > wire.tensor_bytes(ts)
    back["w"].add_(1.0)                     # the received tensor owns its memory
    with pytest.raises(UserError, match="float8"):
        wire.to_record({"b": torch.zeros(2, dtype=torch.float8_e4m3fn)})


def test_coded_messages_cross_flowers_wire_form_unchanged():
    """A codec's message (names with `@` and `/`, int8 / int32 / bfloat16 parts) survives Flower's own serialization
    (the object contents a SuperLink stores and forwards) bit for bit, in order, and its bytes are payload_bytes."""
    from flwr.supercore.inflatable.inflatable_object import get_all_nested_objects
    from flwr.supercore.inflatable.inflatable_utils import inflate_object_from_contents
    from modfl.core.codec import payload_bytes
    g = torch.Generator().manual_seed(0)
    msg = {"@backbone/keys": torch.tensor([0, 2, 5], dtype=torch.int32),
           "@backbone/q": torch.randint(-127, 128, (300,), dtype=torch.int8, generator=g),
           "@backbone/scale": torch.rand(2, generator=g), "@view/idx": torch.tensor([3, 9], dtype=torch.int32),
           "@view/val": torch.randn(2, generator=g), "@head/values": torch.randn(7, generator=g).bfloat16(),
           "plain.weight": torch.randn(4, 3, generator=g)}
    content = RecordDict({"update": wire.to_record(msg)})
    objects = {oid: o.deflate() for oid, o in get_all_nested_objects(content).items()}
    back = wire.from_record(inflate_object_from_contents(content.object_id, objects)["update"])
    assert list(back) == list(msg) and _equal(back, msg)
    assert wire.array_record_bytes(content["update"]) == payload_bytes(msg) == wire.tensor_bytes(msg)


def test_reply_round_trip_and_wrong_keys_refused():
    r = Reply(1, 24, {"a": torch.ones(2)}, 0.5, {"loss": 0.25, "steps": 3})
    lay = {"a": ((2,), torch.float32)}
    back = wire.parse_reply(wire.reply_content(r), 1, lay)
    assert (back.client_id, back.num_samples, back.seconds) == (1, 24, 0.5)
    assert back.metrics == {"loss": 0.25, "steps": 3} and isinstance(back.metrics["steps"], int)
    with pytest.raises(UserError, match="wrong keys"):
        wire.parse_reply(wire.reply_content(r), 1, {**lay, "b": ((1,), torch.float32)})
    # the phase's exact layout (PhaseWork.upload_layout): shape and dtype too, in one line naming the client
    for bad in ({"a": ((3,), torch.float32)}, {"a": ((2,), torch.float16)}):
        with pytest.raises(UserError, match="client 1's update: a has shape") as e:
            wire.parse_reply(wire.reply_content(r), 1, bad)
        assert "\n" not in str(e.value)


def _hello(cfg, ctx):
    import json
    text = json.dumps(cfg, sort_keys=True)
    return client_app.handle(wire.HELLO, wire.server_content(wire.HELLO, client_app.config_hash(text), config=cfg),
                             ctx), client_app.config_hash(text)


def _ctx(pid, n=4, **nc):
    return Context(run_id=1, node_id=9, node_config={"partition-id": pid, "num-partitions": n, **nc},
                   state=RecordDict(), run_config={})


def test_client_keeps_its_state_in_context_and_on_disk(tmp_path):
    cfg = _config()
    ctx = _ctx(2, **{"state-dir": str(tmp_path / "c2")})
    out, h = _hello(cfg, ctx)
    assert out["modfl"]["partition-id"] == 2 and out["modfl"]["num-samples"] == 24
    assert client_app.STATE_KEY in ctx.state
    state0 = wire.from_record(ctx.state[client_app.STATE_KEY])
    keys = [k for k, v in state0.items() if v.is_floating_point()]
    # train every module the toy model has
    from modfl.core import plugins
    _, model = plugins.build_model(cfg["model"])
    mods = tuple(model.partition().names)
    w = PhaseWork(0, 0, "full", (2,), {}, mods, None, tuple(keys), 1)
    rep = client_app.handle(wire.TRAIN, wire.server_content(wire.TRAIN, h, work=w), ctx)
    upd = wire.parse_reply(rep, 2, {k: (tuple(state0[k].shape), state0[k].dtype) for k in keys})
    state1 = wire.from_record(ctx.state[client_app.STATE_KEY])
    assert all(torch.equal(upd.update[k], state1[k] - state0[k]) for k in keys)
    assert any(not torch.equal(state1[k], state0[k]) for k in keys)
    # another process serving this node (no cached node) starts from context.state, not from the initial model
    client_app._NODES.clear()
    st = client_app.handle(wire.STATE, wire.server_content(wire.STATE, h), ctx)
    assert _equal(wire.from_record(st["state"]), state1)
    # a restarted SuperNode (a fresh context) continues from its state directory
    fresh = _ctx(2, **{"state-dir": str(tmp_path / "c2")})
    fresh.state[client_app.CONFIG_KEY] = ctx.state[client_app.CONFIG_KEY]
    st = client_app.handle(wire.STATE, wire.server_content(wire.STATE, h), fresh)
    assert _equal(wire.from_record(st["state"]), state1)
    # broadcasts ride on the next message and are applied before it is handled
    bc = {keys[0]: torch.full_like(state1[keys[0]], 3.0)}
    st = client_app.handle(wire.STATE, wire.server_content(wire.STATE, h, broadcasts=[bc]), ctx)
    assert torch.equal(wire.from_record(st["state"])[keys[0]], bc[keys[0]])


def test_client_refuses_what_it_cannot_serve():
    cfg = _config()
    with pytest.raises(UserError, match="partition-id"):
        client_app.handle(wire.HELLO, RecordDict({"modfl": ConfigRecord({"config-hash": "x"})}),
                          Context(run_id=1, node_id=9, node_config={}, state=RecordDict(), run_config={}))
    with pytest.raises(UserError, match="never sent"):
        client_app.handle(wire.STATE, wire.server_content(wire.STATE, "x"), _ctx(0))
    with pytest.raises(UserError, match="outside"):
        _hello(cfg, _ctx(4))
    with pytest.raises(UserError, match="num-partitions"):
        _hello(cfg, _ctx(0, n=3))
    ctx = _ctx(0)
    _hello(cfg, ctx)
    with pytest.raises(UserError, match="config"):
        client_app.handle(wire.STATE, wire.server_content(wire.STATE, "another"), ctx)


@pytest.mark.parametrize("strategy,extra", [("fedavg", {}), ("adaptive", {"zeta": 2}), ("fedlama", {"phi": 2}),
                                            ("static", {"modules": "2"})])
def test_federation_over_flower_messages_equals_memory_engine(strategy, extra, tmp_path):
    cfg = _config(strategy, **extra)
    mem, fl, tr = _pair(cfg, run_dir=tmp_path)
    _assert_equal_and_billed(mem, fl, tr, tmp_path)


def _assert_equal_and_billed(mem, fl, tr, log_dir):
    assert _equal(mem.federation.global_state, fl.federation.global_state)
    assert fl.federation.state.last_eval == mem.federation.state.last_eval      # iso: the clients' own models
    assert mem.federation.ledger.to_csv() == fl.federation.ledger.to_csv()
    # the message log's tensor payloads are the ledger's bytes, per round x phase x client x direction
    logged = Counter()
    for row in csv.DictReader((log_dir / LOG_FILE).open()):
        if row["record"] in ("download", "update") or row["record"].startswith("broadcast-"):
            logged[(int(row["round"]), int(row["phase_index"]), int(row["client"]), row["direction"])] += \
                int(row["tensor_bytes"])
    ledger = Counter()
    for row in mem.federation.ledger.rows:
        ledger[(row.round, row.phase_index, row.client, row.direction)] += row.bytes
    assert logged == +ledger and sum(ledger.values()) == mem.federation.ledger.total()
    assert mem.federation.ledger.total() > 0 or mem.federation.strategy.evaluates_clients      # iso moves nothing
    # every node ended on what the memory engine's clients hold (the last broadcast was delivered at close), codec
    # state (mirror, residuals) included
    states = {c: wire.from_record(ctx.state[client_app.STATE_KEY]) for c, ctx in
              enumerate(tr.grid.contexts.values())}
    assert all(_equal(states[c], mem.transport.client_states()[c]) for c in states)


CODED = [("fedavg", {}, "topk:0.05", "int8:stochastic"), ("adaptive", {"zeta": 2}, "topk:0.05", "int8:stochastic"),
         ("fedlama", {"phi": 2}, "int8", "int8"), ("static", {"modules": "2"}, "int8", "int8"),
         ("iso", {}, "int8", "int8")]


@pytest.mark.parametrize("strategy,extra,codec,down", CODED)
def test_federation_with_codecs_over_flowers_wire_form_equals_memory_engine(strategy, extra, codec, down, tmp_path):
    """Coded uploads and downlinks through Flower's own serialization: the memory run bitwise, its ledger, and the
    bytes that crossed (the message log) equal to the ledger's, round x phase x client x direction."""
    cfg = _config(strategy, rounds=3, codec=codec, down=down, **extra)
    mem, fl, tr = _pair(cfg, run_dir=tmp_path, grid=FakeGrid(4, serialize=True))
    assert fl.federation.coding is not None
    _assert_equal_and_billed(mem, fl, tr, tmp_path)
    names = {n for m in tr.grid.sent for rec, r in m.content.items() if rec != "modfl" and rec != "state" for n in r}
    assert strategy == "iso" or any(n.startswith("@") for n in names), "coded downlinks crossed"
    if codec.startswith("topk"):
        state = wire.from_record(next(iter(tr.grid.contexts.values())).state[client_app.STATE_KEY])
        assert any(k.startswith("codec/residual/") for k in state)


def test_a_restarted_supernode_keeps_its_residuals(tmp_path):
    """Every node restarted (a fresh context, no cached node) after each phase continues from its state directory:
    the mirror and error-feedback residuals with the model, so the run is still the memory one bitwise."""
    cfg = _config("adaptive", zeta=2, codec="topk:0.05", down="int8:stochastic")
    mem = Assembled(cfg, None)
    mem.federation.run()
    grid = FakeGrid(4, node_config={i: {"state-dir": str(tmp_path / f"node{i}")} for i in range(4)}, serialize=True)
    fl = Assembled(with_transport(cfg, "flower-deployment"), tmp_path, link=grid)
    restarts = []

    def restart(line):
        for node, ctx in grid.contexts.items():
            # nothing of the old context: the config (sent in the hello, which a restarted node does not get again)
            # and the state come from the state dir
            grid.contexts[node] = Context(run_id=1, node_id=node, node_config=ctx.node_config, state=RecordDict(),
                                          run_config={})
        client_app._NODES.clear()
        restarts.append(line["round"])

    from modfl.core.observer import Observer

    class Restarts(Observer):
        def phase_end(self, line, moved):
            restart(line)
    fl.federation.observers.add(Restarts())
    fl.federation.run()
    fl.transport.close()
    assert len(restarts) >= 6
    assert _equal(mem.federation.global_state, fl.federation.global_state)
    assert mem.federation.ledger.to_csv() == fl.federation.ledger.to_csv()
    from modfl.core.rundir import load_tensors
    saved = load_tensors(tmp_path / "node0" / client_app.STATE_FILE)[0]
    assert _equal(saved, mem.transport.client_states()[0])
    assert any(k.startswith("codec/residual/") for k in saved)


def test_a_node_killed_after_saving_its_state_answers_the_message_sent_again_as_it_did_the_first_time(tmp_path):
    """Client 1's SuperNode answers round 1's second phase - its new state saved in its state dir - and is killed
    before the reply leaves: the SuperLink says "node unavailable", the node is restarted (a fresh context, its state
    dir) and the server sends the same message again. The node answers it from the state it had before it (with
    codecs its mirror and residuals are not moved twice), so the run is still the memory one bitwise."""
    cfg = _config("adaptive", zeta=2, rounds=2, codec="topk:0.05", down="int8:stochastic")
    mem = Assembled(cfg, None)
    mem.federation.run()

    class DiesBeforeItsReplyLeaves(FakeGrid):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            self.died = 0

        def push_messages(self, messages):
            messages = list(messages)
            ids = super().push_messages(messages)
            for m in messages:
                node = m.metadata.dst_node_id
                if not self.died and m.metadata.group_id == "r1p1" and node == 7001 and \
                        m.metadata.message_type == wire.TRAIN:
                    self.died += 1
                    # it answered (and saved its state); the reply never reached the SuperLink
                    self.lose_reply(m)
                    self.restart(node)
            return ids

    grid = DiesBeforeItsReplyLeaves(4, node_config={i: {"state-dir": str(tmp_path / f"node{i}")} for i in range(4)},
                                    serialize=True)
    fl = Assembled(with_transport(cfg, "flower-deployment", poll_s=0.01, reply_timeout_s=20), tmp_path, link=grid)
    fl.federation.run()
    fl.transport.close()
    assert grid.died == 1
    again = [m for m in grid.sent if m.metadata.group_id == "r1p1" and m.metadata.dst_node_id == 7001
             and m.metadata.message_type == wire.TRAIN]
    assert len(again) == 2 and again[0].content is again[1].content      # the same message, sent again
    assert _equal(mem.federation.global_state, fl.federation.global_state)
    assert mem.federation.ledger.to_csv() == fl.federation.ledger.to_csv()
    from modfl.core.rundir import load_tensors
    assert _equal(load_tensors(tmp_path / "node1" / client_app.STATE_FILE)[0], mem.transport.client_states()[1])


def test_iso_and_resume_use_the_clients_states(tmp_path):
    from modfl.session import finish_run
    cfg = _config("iso", rounds=2)
    mem = Assembled(cfg, None)
    mem.federation.run()
    n = 4
    (tmp_path / "iso").mkdir()
    fl = Assembled(with_transport(cfg, "flower-deployment"), tmp_path / "iso", link=FakeGrid(n))
    fl.federation.run()
    assert fl.federation.state.last_eval == mem.federation.state.last_eval
    # the run's end as modfl train does it: iso's final client models are pulled before the transport closes
    finish_run(fl, tmp_path / "iso")
    from safetensors.torch import load_file
    clients = load_file(str(tmp_path / "iso" / "final_clients.safetensors"))
    assert _equal({k.split("/", 1)[1]: v for k, v in clients.items() if k.startswith("3/")},
                  mem.transport.client_states()[3])
    # resume: a new transport (fresh nodes) gets the checkpointed client states back
    cfg = _config("adaptive", rounds=3)
    cfg["run"]["rounds"] = 2
    n = 4
    first = Assembled(with_transport(cfg, "flower-deployment"), tmp_path, link=FakeGrid(n))
    first.federation.run()
    cfg3 = _config("adaptive", rounds=3)
    cont = Assembled(with_transport(cfg3, "flower-deployment"), tmp_path, link=FakeGrid(n))
    assert cont.federation.resume() == 2
    cont.federation.run()
    straight = Assembled(cfg3, None)
    straight.federation.run()
    assert _equal(cont.federation.global_state, straight.federation.global_state)


def test_client_failure_is_one_line_naming_the_client():
    cfg = _config("fedavg", rounds=1)
    grid = FakeGrid(4)
    tr = FlowerTransport(grid, cfg, 4)
    w = PhaseWork(0, 0, "full", (0, 1), {}, ("nope",), None, ("not.a.key",), 1)
    with pytest.raises(UserError) as e:
        list(tr.run_phase(w))
    assert "client" in str(e.value) and "\n" not in str(e.value)


def test_too_few_nodes_and_duplicate_partitions_are_refused():
    cfg = _config("fedavg", rounds=1)
    with pytest.raises(UserError, match="only 3 of 4"):
        FlowerTransport(FakeGrid(3), cfg, 4, wait_nodes_s=0.0, poll_s=0.0)
    grid = FakeGrid(4, node_config={3: {"partition-id": 2}})
    with pytest.raises(UserError, match="both say partition-id=2"):
        FlowerTransport(grid, cfg, 4)


def test_missing_extra_is_one_line_with_the_install_command(monkeypatch):
    import importlib.util
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a))
    with pytest.raises(UserError) as e:
        flower_pkg.require_flower(simulation=True)
    assert "pip install 'modfl[flower]'" in str(e.value) and "ray" in str(e.value) and "\n" not in str(e.value)
    from modfl.engines.flower.plugin import PLUGIN
    with pytest.raises(UserError, match="modfl\\[flower\\]"):
        PLUGIN.factory(None)


def test_cli_without_the_extra_says_how_to_install_it(tmp_path):
    import subprocess
    import sys
    # a Python where flwr and ray cannot be found, as after a plain `pip install modfl`
    code = ("import importlib.util, sys\n"
            "real = importlib.util.find_spec\n"
            "importlib.util.find_spec = lambda n, *a: None if n.split('.')[0] in ('flwr', 'ray') else real(n, *a)\n"
            "sys.argv = ['modfl', 'train', '--model', 'toy', '--clients', '2', '--rounds', '1', '--transport', "
            f"'flower', '--out', {str(tmp_path)!r}]\n"
            "from modfl.cli import main\nmain()\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, r.stderr[-2000:]
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "pip install 'modfl[flower]'" in lines[0], r.stderr
    assert not any(tmp_path.iterdir()), "no run directory is left behind"
