"""Client sampling per phase (`--clients-per-round m`) for fedavg, static and adaptive (strategies/sampling.py):
each phase draws m distinct clients, seeded by run seed, round and phase; participants start every phase from the
global model; the ledger is exactly the announced cost; m = n is the run without sampling, bitwise."""

from __future__ import annotations

import json

import pytest
import torch

from modfl.core.statedict import states_equal
from modfl.core.transport import PhaseWork
from modfl.strategies.adaptive import top_zeta

from cliutil import main  # noqa: E402
from fedutil import toy_federation


def _phase_lines(fed):
    return [ln for ln in fed.metrics_lines if ln.get("type") == "phase"]


def _spy_participants(asm):
    """Record each phase's clients, and whether each starts the phase holding the server's model."""
    fed, seen = asm.federation, []
    orig = asm.transport.run_phase

    def spy(work: PhaseWork):
        synced = []
        for cid in work.clients:
            st = dict(asm.transport.runners[cid].state)
            st.update(work.download)
            synced.append(states_equal(st, fed.global_state, list(fed.key_module)))
        seen.append((work.round, tuple(work.clients), all(synced)))
        return orig(work)
    asm.transport.run_phase = spy
    return seen


def test_fedavg_samples_m_clients_per_round_and_its_ledger_is_2Rmw():
    asm = toy_federation("fedavg", clients=5, rounds=4, extra={"clients_per_round": 2})
    seen = _spy_participants(asm)
    s = asm.federation.run()
    assert len(seen) == 4 and all(len(c) == 2 and len(set(c)) == 2 and list(c) == sorted(c) for _, c, _ in seen)
    assert all(ok for _, _, ok in seen)                 # every participant starts from w^r
    assert len({c for _, c, _ in seen}) > 1             # fresh draws
    w = asm.federation.ctx.model_bytes
    assert s["bytes_total"] == 2 * 4 * 2 * w
    est = asm.strategy.estimate_cost(asm.federation.ctx)
    assert est.exact and est.low == s["bytes_total"] and est.formula == "2Rm|w|"
    # the same seed draws the same cohorts; another seed others
    again = toy_federation("fedavg", clients=5, rounds=4, extra={"clients_per_round": 2})
    seen2 = _spy_participants(again)
    again.federation.run()
    assert [c for _, c, _ in seen2] == [c for _, c, _ in seen]
    other = toy_federation("fedavg", clients=5, rounds=4, seed=1, extra={"clients_per_round": 2})
    seen3 = _spy_participants(other)
    other.federation.run()
    assert [c for _, c, _ in seen3] != [c for _, c, _ in seen]


@pytest.mark.parametrize("strategy,extra", [("adaptive", {"zeta": 2}), ("static", {"modules": "35"})])
def test_two_phase_methods_sample_each_phase_and_bill_Rm_3w_plus_wM(strategy, extra):
    asm = toy_federation(strategy, clients=5, rounds=3, extra={**extra, "clients_per_round": 3})
    seen = _spy_participants(asm)
    s = asm.federation.run()
    fed = asm.federation
    assert len(seen) == 6 and all(len(c) == 3 for _, c, _ in seen) and all(ok for _, _, ok in seen)
    assert any(seen[2 * r][1] != seen[2 * r + 1][1] for r in range(3))    # phase 2 draws its own cohort
    w = fed.ctx.model_bytes
    sel = lambda h: sum(fed.ctx.module_bytes[m] for m in h["selected"])  # noqa: E731
    assert s["bytes_total"] == sum(3 * (3 * w + sel(h)) for h in asm.strategy.history)
    est = asm.strategy.estimate_cost(fed.ctx)
    assert est.low <= s["bytes_total"] <= est.high and est.formula == "Rm(3|w|+|w[M~]|)"
    if strategy == "adaptive":
        assert all(tuple(h["selected"]) == top_zeta(h["similarity"], fed.ctx.modules, 2)
                   for h in asm.strategy.history)
    # the metrics name each phase's participants
    for ln, (_, clients, _) in zip(_phase_lines(fed), seen):
        assert ln["participants"] == list(clients)


@pytest.mark.parametrize("strategy,extra", [("fedavg", {}), ("adaptive", {"zeta": 2})])
def test_m_equal_to_n_is_the_run_without_sampling_bitwise(strategy, extra):
    plain = toy_federation(strategy, clients=3, rounds=2, extra=extra)
    sampled = toy_federation(strategy, clients=3, rounds=2, extra={**extra, "clients_per_round": 3})
    a, b = plain.federation.run(), sampled.federation.run()
    assert a["bytes_total"] == b["bytes_total"]
    assert plain.federation.ledger.rows == sampled.federation.ledger.rows
    assert states_equal(plain.federation.global_state, sampled.federation.global_state)


@pytest.mark.parametrize("name,params", [("fedavg", {"clients_per_round": 2}),
                                         ("adaptive", {"zeta": 2, "clients_per_round": 2}),
                                         ("static", {"modules": "35", "clients_per_round": 1})])
def test_contract_kit_passes_with_sampling(name, params):
    """Phase consistency, determinism, the cost estimate against the ledger and resume (the plugin kit's checks)."""
    from modfl.core import plugins
    from modfl.testing import check_strategy_plugin
    check_strategy_plugin(plugins.load("strategies", name), params, rounds=3, strict_sync=True)


def test_cli_refuses_more_than_n_in_one_line_and_cost_predicts_sampling(capsys, tmp_path):
    code, _, err = main(capsys, "train", "--model", "toy", "--strategy", "adaptive", "--clients", "3",
                        "--clients-per-round", "4", "--rounds", "1", "--out", str(tmp_path))
    assert code == 2 and "Traceback" not in err and "--clients-per-round 4 exceeds the federation's 3 clients" in err
    assert not any(tmp_path.iterdir())      # refused before any run directory was made
    code, out, err = main(capsys, "cost", "--model", "toy", "--clients", "10", "--rounds", "5", "--strategy", "t1",
                          "--strategy", "m35", "--clients-per-round", "4", "--json")
    assert code == 0, err
    rows = {r["method"]: r for r in json.loads(out)}
    assert rows["t1"]["formula"] == "2Rm|w|" and rows["m35"]["formula"] == "Rm(3|w|+|w[M~]|)"
    code, out, _ = main(capsys, "cost", "--model", "toy", "--clients", "10", "--rounds", "5", "--strategy", "t1",
                        "--json")
    full = json.loads(out)[0]["bytes_low"]
    # 2Rm|w| against n|w|(2R+1)
    assert rows["t1"]["bytes_low"] * 10 * 11 == full * 2 * 5 * 4


def test_a_sampled_run_resumed_mid_way_ends_as_the_uninterrupted_run(capsys, tmp_path):
    args = ["train", "--model", "toy", "--strategy", "adaptive", "--clients", "4", "--clients-per-round", "2",
            "--samples-per-client", "16", "--eval-every", "0", "--threads", "1", "--json", "--out", str(tmp_path)]
    code, out, err = main(capsys, *args, "--rounds", "2", "--name", "cut")
    assert code == 0, err
    cut = json.loads(out)["run_dir"]
    code, out, err = main(capsys, "train", "--resume", cut, "--rounds", "4", "--json")
    assert code == 0, err
    code, out2, err = main(capsys, *args, "--rounds", "4", "--name", "whole")
    assert code == 0, err
    whole = json.loads(out2)["run_dir"]
    from pathlib import Path

    from safetensors.torch import load_file
    a, b = load_file(str(Path(cut) / "final.safetensors")), load_file(str(Path(whole) / "final.safetensors"))
    assert a.keys() == b.keys() and all(a[k].equal(b[k]) for k in a)
    assert (Path(cut) / "ledger.csv").read_text() == (Path(whole) / "ledger.csv").read_text()


@pytest.mark.parametrize("strategy,extra", [("fedavg", {}), ("adaptive", {"zeta": 2})])
def test_sampling_with_codecs_both_ways_every_participant_starts_from_the_servers_model(strategy, extra):
    """Clients that sat out hold no current mirror, so the coded downlink sends them values (core/coding.py); every
    participant still starts each phase bitwise from the server's model, and the ledger is what was predicted."""
    asm = toy_federation(strategy, clients=4, rounds=4, extra={**extra, "clients_per_round": 2},
                         codec="topk:0.1", down_codec="int8:stochastic")
    fed, checks = asm.federation, []
    for node in asm.transport.runners.values():
        def receive(tensors, node=node, orig=node.receive):
            orig(tensors)
            if tensors:     # (the empty end-of-phase broadcast: nothing is broadcast with sampling)
                checks.append(all(torch.equal(node.state[k], fed.global_state[k]) for k in fed.key_module))
        node.receive = receive
    predicted = []
    real = fed.phase_bytes
    fed.phase_bytes = lambda plan: predicted.append(real(plan)) or predicted[-1]
    fed.run()
    phases = [ln for ln in fed.metrics_lines if ln["type"] == "phase"]
    assert len(checks) == sum(len(ln["participants"]) for ln in phases) and all(checks)
    assert [ln["bytes_up"] + ln["bytes_down"] for ln in phases] == predicted
