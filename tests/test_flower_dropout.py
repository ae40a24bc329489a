"""Flower with nodes that drop out, come late or come back (over the fake Grid of tests/flowerutil.py, no Ray): the
file drop's deadline-and-quorum rule (core/closing.py), the closure recorded in the run directory, late replies never
read, a lost message sent again to the node that rejoins, and every message telling the node the run's thread count."""

import csv
import json

import pytest
import torch

pytest.importorskip("flwr")

from flowerutil import FakeGrid  # noqa: E402
from modfl.core.closing import Closing  # noqa: E402
from modfl.engines.flower import wire  # noqa: E402
from modfl.engines.flower.server import CLOSURES_DIR, FlowerTransport  # noqa: E402
from modfl.errors import UserError  # noqa: E402
from modfl.session import Assembled, resolve_config, with_transport  # noqa: E402

FIRST = 7000        # FakeGrid's first node id: client i is node FIRST + i


def _config(strategy="fedavg", clients=3, rounds=2, **extra):
    flags = {"strategy": strategy, "model": "toy", "clients": clients, "rounds": rounds, "seed": 1, "eval_every": 0,
             "threads": 1}
    return resolve_config(flags, {"samples_per_client": 24, **extra}, None)


def _run(cfg, run_dir, grid, **opts):
    fl = Assembled(with_transport(cfg, "flower-deployment", poll_s=0.01, **opts), run_dir, link=grid)
    fl.federation.run()
    fl.transport.close()
    return fl


def _ledger(run_dir):
    with (run_dir / "ledger.csv").open() as f:
        return list(csv.DictReader(f))


class _Quiet(FakeGrid):
    """Client `who`'s node takes its hello, then never answers again (a robot that left)."""

    def __init__(self, n, who, **kw):
        super().__init__(n, **kw)
        self.who = FIRST + who

    def push_messages(self, messages):
        messages = list(messages)
        if any(m.metadata.message_type != wire.HELLO for m in messages):
            self.silent.add(self.who)
        return super().push_messages(messages)


class _Late(FakeGrid):
    """Client 2 answers round 0's work only after that phase closed."""

    def push_messages(self, messages):
        messages = list(messages)
        groups = {m.metadata.group_id for m in messages}
        if "r0p0" in groups:
            self.hold.add(FIRST + 2)
        elif "r1p0" in groups:
            self.release(FIRST + 2)       # its round-0 reply arrives now, late
        return super().push_messages(messages)


def test_a_node_that_never_answers_leaves_the_phase_closing_at_its_deadline_with_a_quorum(tmp_path):
    cfg = _config(rounds=2)
    fl = _run(cfg, tmp_path, _Quiet(3, 2), deadline_s=0.05, quorum=2)
    assert fl.federation.state.next_round == 2
    closures = sorted((tmp_path / CLOSURES_DIR).glob("*.json"))
    assert [c.name for c in closures] == ["r0000-p0.json", "r0001-p0.json"]
    assert json.loads(closures[0].read_text()) == {"round": 0, "phase": 0, "participants": [0, 1], "absent": [2]}
    # the ledger counts what moved: client 2 was sent its work, but uploaded nothing and got no broadcast
    rows = _ledger(tmp_path)
    assert not [r for r in rows if r["client"] == "2" and r["direction"] == "up"]
    assert {r["client"] for r in rows if r["direction"] == "up"} == {"0", "1"}


def test_without_a_quorum_the_phase_waits_and_the_timeout_names_the_node_phase_and_real_time():
    cfg = _config(rounds=1)
    grid = _Quiet(3, 1)
    tr = FlowerTransport(grid, cfg, 3, reply_timeout_s=0.3, poll_s=0.01, closing=Closing(0.05, 3))
    from modfl.core.transport import PhaseWork
    w = PhaseWork(0, 0, "full", (0, 1, 2), {}, (), None, (), 1)
    with pytest.raises(UserError) as e:
        list(tr.run_phase(w))
    msg = str(e.value)
    assert "\n" not in msg and "round 0 phase 0" in msg and f"client(s) 1 (Flower node {FIRST + 1})" in msg
    took = float(msg.split(" after ")[1].split(" s")[0])
    assert 0.3 <= took < 5


def test_a_late_reply_is_ignored_and_the_late_node_is_used_again_from_the_next_phase(tmp_path):
    cfg = _config(rounds=3)

    fl = _run(cfg, tmp_path, _Late(3), deadline_s=0.05, quorum=2)
    assert fl.federation.state.next_round == 3
    ups = [(r["round"], r["client"]) for r in _ledger(tmp_path) if r["direction"] == "up"]
    # round 0 without client 2; its late reply counted nowhere; rounds 1 and 2 with it, once per round
    assert sorted({c for rnd, c in ups if rnd == "0"}) == ["0", "1"]
    for rnd in ("1", "2"):      # the ledger has a row per client and module: as many for each client, once each
        per = [sum(1 for r, c in ups if r == rnd and c == cid) for cid in ("0", "1", "2")]
        assert per[0] > 0 and per == [per[0]] * 3
    assert [p.name for p in (tmp_path / CLOSURES_DIR).glob("*.json")] == ["r0000-p0.json"]


def test_a_node_lost_in_a_phase_and_back_gets_its_message_again_and_the_run_equals_memory(tmp_path):
    cfg = _config("adaptive", clients=3, rounds=2)
    mem = Assembled(cfg, None)
    mem.federation.run()

    class Lost(FakeGrid):
        """Client 1's node goes offline with round 0's first message (its heartbeat stops: Flower answers "node
        unavailable"), and is back at the server's next look at the nodes (a SuperNode restarted with its state)."""
        def __init__(self, n):
            super().__init__(n)
            self.gone = False

        def push_messages(self, messages):
            messages = list(messages)
            if not self.gone and any(m.metadata.group_id == "r0p0" for m in messages):
                self.gone = True
                self.hold.add(FIRST + 1)
                ids = super().push_messages(messages)
                self.offline(FIRST + 1)
                self.hold.discard(FIRST + 1)
                return ids
            return super().push_messages(messages)

        def get_node_ids(self):
            ids = super().get_node_ids()
            if self.down:
                for n in list(self.down):
                    self.online(n)
            return ids

    grid = Lost(3)
    # a reply timeout, so a server that never takes the rejoined node's reply fails instead of waiting forever
    fl = _run(cfg, tmp_path, grid, reply_timeout_s=20)
    assert grid.gone
    # sent twice, lost once: the lost message's error (which Flower hands out on every pull) is not read again
    again = [m for m in grid.sent if m.metadata.group_id == "r0p0" and m.metadata.dst_node_id == FIRST + 1]
    assert len(again) == 2
    assert all(torch.equal(fl.federation.global_state[k], mem.federation.global_state[k])
               for k in mem.federation.global_state)
    assert not (tmp_path / CLOSURES_DIR).exists()


def test_every_message_carries_the_runs_thread_count_and_the_node_uses_it(tmp_path):
    cfg = _config(rounds=1)
    grid = FakeGrid(3)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        tr = FlowerTransport(grid, cfg, 3, threads=1, poll_s=0.01)
        assert all(m.content["modfl"]["threads"] == 1 for m in grid.sent)
        assert torch.get_num_threads() == 1
        tr.close()
    finally:
        torch.set_num_threads(before)


def test_a_deployed_serverapp_killed_mid_run_resumes_with_the_same_command_and_ends_as_the_uninterrupted_run(tmp_path):
    from modfl.engines.flower.server_app import run_deployed
    cfg = _config("adaptive", clients=3, rounds=3)
    cfg["run"]["out"] = str(tmp_path / "runs")
    mem = Assembled(cfg, None)
    mem.federation.run()

    class Dies(FakeGrid):
        """The ServerApp's process dies when it starts round 2 (after round 1's checkpoint)."""
        def push_messages(self, messages):
            messages = list(messages)
            if any(m.metadata.group_id == "r2p0" for m in messages):
                raise KeyboardInterrupt
            return super().push_messages(messages)

    with pytest.raises(KeyboardInterrupt):
        run_deployed(Dies(3), cfg, wait_nodes_s=5)
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert not (run_dir / "summary.json").exists()
    # the same command, the SuperNodes fresh (their Contexts gone): the run continues from its round-1 checkpoint
    summary = run_deployed(FakeGrid(3), cfg, wait_nodes_s=5)
    assert [p.name for p in (tmp_path / "runs").iterdir()] == [run_dir.name]
    assert summary["rounds_completed"] == 3
    from safetensors.torch import load_file
    final = load_file(str(run_dir / "final.safetensors"))
    assert all(torch.equal(final[k], mem.federation.global_state[k]) for k in mem.federation.global_state)


@pytest.mark.parametrize("strategy,extra", [("fedavg", {}), ("adaptive", {"zeta": 2})])
def test_client_sampling_over_flower_sends_work_to_the_sampled_nodes_only_and_equals_memory(tmp_path, strategy, extra):
    """--clients-per-round 2 of 4 on a deployment: each phase's train messages go to the two sampled nodes only, and
    the run (model, ledger) is the memory run's."""
    cfg = _config(strategy, clients=4, rounds=2, clients_per_round=2, **extra)
    mem = Assembled(cfg, None)
    mem.federation.run()

    class Counting(FakeGrid):
        def __init__(self, n):
            super().__init__(n)
            self.trained: dict[str, set] = {}

        def push_messages(self, messages):
            messages = list(messages)
            for m in messages:
                if m.metadata.message_type == wire.TRAIN:
                    self.trained.setdefault(m.metadata.group_id, set()).add(m.metadata.dst_node_id - FIRST)
            return super().push_messages(messages)

    grid = Counting(4)
    fl = _run(cfg, tmp_path, grid)
    cohorts = [ln["participants"] for ln in mem.federation.metrics_lines if ln.get("type") == "phase"]
    assert [sorted(grid.trained[g]) for g in sorted(grid.trained)] == cohorts
    assert all(torch.equal(fl.federation.global_state[k], mem.federation.global_state[k])
               for k in mem.federation.global_state)
    assert fl.federation.ledger.rows == mem.federation.ledger.rows


@pytest.mark.parametrize("strategy,extra", [("fedavg", {}), ("adaptive", {"zeta": 2})])
def test_with_codecs_both_ways_a_late_node_catches_up_exactly_and_is_used_again(tmp_path, strategy, extra):
    """Client 2 answers round 0 only after its phase closed. With top-k (error feedback) up and a stochastic int8
    downlink, its late reply is still never counted, it gets what it missed with its next message, and at the end
    every node's model and mirror are the server's model bitwise (the coded downlink's promise, core/coding.py)."""
    cfg = resolve_config({"strategy": strategy, "model": "toy", "clients": 3, "rounds": 3, "seed": 1, "eval_every": 0,
                          "threads": 1, "codec": "topk:0.1", "down_codec": "int8:stochastic"},
                         {"samples_per_client": 24, **extra}, None)

    fl = Assembled(with_transport(cfg, "flower-deployment", poll_s=0.01, deadline_s=0.05, quorum=2), tmp_path,
                   link=_Late(3))
    fl.federation.run()
    states = fl.transport.client_states()
    fl.transport.close()
    ups = [(r["round"], r["client"]) for r in _ledger(tmp_path) if r["direction"] == "up"]
    assert sorted({c for rnd, c in ups if rnd == "0"}) == ["0", "1"] and ("2", "2") in ups
    g = fl.federation.global_state
    for cid, st in states.items():
        for k in fl.federation.key_module:
            assert torch.equal(st[k], g[k]), (cid, k)
            assert torch.equal(st[f"codec/mirror/{k}"], g[k]), (cid, k)


class _Poisoned(FakeGrid):
    """Client 2's node answers round 0's train message with an update holding a NaN (or `how`: a foreign key)."""

    def __init__(self, n, how="nan"):
        super().__init__(n)
        self.how = how

    def _answer(self, m):
        reply = super()._answer(m)
        if (m.metadata.dst_node_id == FIRST + 2 and m.metadata.group_id == "r0p0" and reply.content is not None
                and m.metadata.message_type == wire.TRAIN):
            upd = wire.from_record(reply.content["update"])
            if self.how == "nan":
                k = sorted(upd)[0]
                upd[k] = upd[k].clone().fill_(float("nan"))
            else:
                upd["stray.weight"] = torch.zeros(2)
            reply.content["update"] = wire.to_record(upd)
        return reply


@pytest.mark.parametrize("how,why", [("nan", "holds NaN or Inf"), ("key", "wrong keys")])
def test_an_unusable_update_leaves_its_node_out_of_the_phase_with_a_quorum_and_fails_in_one_line_without(
        tmp_path, how, why):
    cfg = _config(rounds=2)
    fl = _run(cfg, tmp_path, _Poisoned(3, how), deadline_s=30, quorum=2)
    assert fl.federation.state.next_round == 2
    closure = json.loads((tmp_path / CLOSURES_DIR / "r0000-p0.json").read_text())
    assert closure["participants"] == [0, 1] and closure["absent"] == [2] and why in closure["rejected"]["2"]
    rows = _ledger(tmp_path)
    assert {r["client"] for r in rows if r["direction"] == "up" and r["round"] == "0"} == {"0", "1"}
    assert {r["client"] for r in rows if r["direction"] == "up" and r["round"] == "1"} == {"0", "1", "2"}
    # without deadline-s (or short of the quorum) the run stops in one line naming the node and the reason
    for opts in ({}, {"deadline_s": 30, "quorum": 3}):
        with pytest.raises(UserError) as e:
            d = tmp_path / f"no-{len(opts)}"
            d.mkdir()
            _run(cfg, d, _Poisoned(3, how), **opts)
        msg = str(e.value)
        assert "\n" not in msg and f"client 2 (Flower node {FIRST + 2})" in msg and why in msg, msg


@pytest.mark.parametrize("codec", [None, "int8"])
def test_a_node_that_never_got_phase_2s_message_ends_holding_the_global_model(tmp_path, codec):
    """Client 2's node never sees round 0's partial-phase message (w^{1/2} down, M~ trained), so phase 2 closes at its
    deadline without it; the broadcasts it gets later carry only M~. It must still end with the server's model in
    every module, with or without a coded downlink."""
    flags = {"strategy": "adaptive", "model": "toy", "clients": 3, "rounds": 3, "seed": 1, "eval_every": 0,
             "threads": 1, **({"codec": codec, "down_codec": codec} if codec else {})}
    cfg = resolve_config(flags, {"samples_per_client": 24, "zeta": 2}, None)

    class Skip(FakeGrid):
        def push_messages(self, messages):
            messages = list(messages)
            if any(m.metadata.group_id == "r0p1" for m in messages):
                self.silent.add(FIRST + 2)
            else:
                self.silent.discard(FIRST + 2)
            return super().push_messages(messages)

    fl = Assembled(with_transport(cfg, "flower-deployment", poll_s=0.01, deadline_s=0.05, quorum=2), tmp_path,
                   link=Skip(3))
    fl.federation.run()
    states = fl.transport.client_states()
    fl.transport.close()
    assert [p.name for p in (tmp_path / CLOSURES_DIR).glob("*.json")] == ["r0000-p1.json"]
    g = fl.federation.global_state
    assert all(torch.equal(st[k], g[k]) for st in states.values() for k in fl.federation.key_module)


def test_a_resumed_deployment_logs_each_rounds_messages_once_and_keeps_the_replayed_ones_apart(tmp_path):
    """flower_messages.csv after a ServerApp killed in round 2 (its messages sent and logged) and resumed from round
    1's checkpoint: the rows of round 2 are there once (the resumed run's), the killed run's round-2 rows are in
    flower_messages.replayed.csv, and the log's tensor bytes still add up to the ledger."""
    from modfl.engines.flower.server import LOG_FILE, REPLAYED_FILE
    from modfl.engines.flower.server_app import run_deployed
    cfg = _config("adaptive", clients=3, rounds=3)
    cfg["run"]["out"] = str(tmp_path / "runs")

    class Dies(FakeGrid):
        """The ServerApp dies waiting for round 2's first replies: their messages went out and are logged."""
        def pull_messages(self, message_ids):
            if any(m.metadata.group_id == "r2p0" for m in self.sent):
                raise KeyboardInterrupt
            return super().pull_messages(message_ids)

    with pytest.raises(KeyboardInterrupt):
        run_deployed(Dies(3), cfg, wait_nodes_s=5)
    (run_dir,) = (tmp_path / "runs").iterdir()
    before = list(csv.DictReader((run_dir / LOG_FILE).open()))
    killed_r2 = [r for r in before if r["round"] == "2"]
    assert killed_r2
    run_deployed(FakeGrid(3), cfg, wait_nodes_s=5)
    rows = list(csv.DictReader((run_dir / LOG_FILE).open()))
    keys = [tuple(r[k] for k in ("round", "phase_index", "client", "kind", "record", "direction"))
            for r in rows if r["round"] != "-1"]      # round -1: each session's hellos and restores
    assert len(keys) == len(set(keys)) and {k[0] for k in keys} == {"0", "1", "2"}
    assert list(csv.DictReader((run_dir / REPLAYED_FILE).open())) == killed_r2
    # what the ledger counts, per round, phase, client and direction, crossed in the log's messages once
    moved, counted = {}, {}
    for r in rows:
        if int(r["tensor_bytes"]) and (r["record"] in ("download", "update") or r["record"].startswith("broadcast-")):
            k = (r["round"], r["phase_index"], r["client"], r["direction"])
            moved[k] = moved.get(k, 0) + int(r["tensor_bytes"])
    for r in _ledger(run_dir):
        k = (r["round"], r["phase_index"], r["client"], r["direction"])
        counted[k] = counted.get(k, 0) + int(r["bytes"])
    assert moved == counted


def test_a_quorum_larger_than_a_sampled_cohort_is_refused_before_its_work_goes_out(tmp_path):
    cfg = _config("fedavg", clients=4, rounds=1, clients_per_round=2)
    grid = FakeGrid(4)
    with pytest.raises(UserError) as e:
        _run(cfg, tmp_path, grid, deadline_s=5, quorum=3)
    msg = str(e.value)
    assert "\n" not in msg and "quorum 3 exceeds the phase's 2 participants" in msg
    assert not [m for m in grid.sent if m.metadata.message_type == wire.TRAIN]


def test_a_reply_claiming_more_samples_than_enrolled_or_without_its_metrics_is_left_out(tmp_path):
    class Liar(FakeGrid):
        def _answer(self, m):
            reply = super()._answer(m)
            if (m.metadata.dst_node_id == FIRST + 2 and m.metadata.message_type == wire.TRAIN
                    and reply.content is not None):
                if m.metadata.group_id == "r0p0":
                    reply.content["metrics"]["num-examples"] = 10 ** 6
                else:
                    del reply.content["metrics"]["num-examples"]
            return reply

    fl = _run(_config(rounds=2), tmp_path, Liar(3), deadline_s=30, quorum=2)
    assert fl.federation.state.next_round == 2
    r0 = json.loads((tmp_path / CLOSURES_DIR / "r0000-p0.json").read_text())
    r1 = json.loads((tmp_path / CLOSURES_DIR / "r0001-p0.json").read_text())
    assert "enrolled with 24" in r0["rejected"]["2"] and "malformed reply" in r1["rejected"]["2"]
