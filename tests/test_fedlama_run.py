"""FedLAMA on the toy model: what stays local, what is averaged, what the ledger counts, resume, CLI."""

import json
import math
import os
import subprocess
from collections import defaultdict

import pytest
import torch

from modfl.core.statedict import states_equal
from modfl.session import resolve_config, resume_run, start_run
from modfl.strategies.fedlama import sync_set

from fedutil import toy_federation



def _fedlama(clients=3, rounds=3, **extra):
    extra = {"phi": 2, "warmup_rounds": 0, **extra}
    return toy_federation("fedlama", clients=clients, rounds=rounds, extra=extra)


def _capture_uploaded_copies(asm):
    """Record, per round, each client's copy of every uploaded key right after it trained (before averaging)."""
    seen = defaultdict(dict)
    orig = asm.transport.run_phase

    def spy(work):
        for reply in orig(work):
            st = asm.transport.runners[reply.client_id].state
            seen[work.round][reply.client_id] = {k: st[k].clone() for k in work.upload_keys}
            yield reply

    asm.transport.run_phase = spy
    return seen


def _expected_bytes(strategy, key_bytes):
    """sum over rounds of the synced layers' bytes, from the interval rule and the recorded adjustments."""
    k = [1] * len(strategy.layers)
    per_round = []
    for row in strategy.history:
        t = row["round"] + 1
        synced = sync_set(t, k)
        assert row["synced"] == synced
        per_round.append(sum(key_bytes[x] for x in strategy.sync_keys(synced)))
        if "relaxed" in row:
            k = [strategy.phi if i in row["relaxed"] else 1 for i in range(len(k))]
    return per_round


def test_before_the_first_adjustment_every_layer_syncs_like_unweighted_fedavg():
    asm = _fedlama(rounds=2, warmup_rounds=6)
    fed = asm.federation
    s = fed.run()
    n, R, w = 3, 2, fed.ctx.model_bytes
    assert s["bytes_total"] == n * w * (2 * R + 1) and s["strategy"] == "fedlama"
    states = asm.transport.client_states()
    keys = list(fed.key_module)
    for c in range(1, n):
        assert states_equal(states[0], states[c], keys)
    assert states_equal(states[0], fed.global_state, keys)
    # equal sample counts: the unweighted mean is FedAvg's (compared after one round: Adam amplifies rounding later)
    one, ref = _fedlama(rounds=1, warmup_rounds=6), toy_federation("fedavg", clients=3, rounds=1)
    one.federation.run()
    ref.federation.run()
    for k in keys:
        torch.testing.assert_close(one.federation.global_state[k], ref.federation.global_state[k],
                                   rtol=1e-6, atol=1e-8)


def test_unsynced_layers_stay_local_and_synced_layers_are_equal():
    asm = _fedlama(rounds=3)          # adjustment after round 2; round 3 syncs only the k = 1 layers
    fed, strat = asm.federation, asm.strategy
    fed.run()
    relaxed = [i for i, k in enumerate(strat.intervals) if k == 2]
    kept = [i for i, k in enumerate(strat.intervals) if k == 1]
    assert relaxed and kept
    relaxed_keys = [k for i in relaxed for k in strat.layers[i].keys]
    synced_keys = strat.sync_keys(kept)
    states = asm.transport.client_states()
    for key in relaxed_keys:
        assert not torch.equal(states[0][key], states[1][key]), f"{key} was not relaxed but is equal on clients"
    for c in (1, 2):
        assert states_equal(states[0], states[c], synced_keys)
    assert states_equal(states[0], fed.global_state, synced_keys)
    # round 3 moved exactly the synced keys, up and down, and nothing of the relaxed layers
    led = fed.ledger.by("round", "direction", "client")
    sb = sum(fed.ctx.key_bytes[k] for k in synced_keys)
    assert all(led[(2, d, c)] == sb for d in ("up", "down") for c in range(3))
    assert {r.module for r in fed.ledger.rows if r.round == 2} <= {fed.key_module[k] for k in synced_keys}


def test_relaxed_layers_average_the_clients_drifted_copies():
    asm = _fedlama(rounds=4)
    fed, strat = asm.federation, asm.strategy
    copies = _capture_uploaded_copies(asm)
    fed.run()
    relaxed = strat.history[1]["relaxed"]          # intervals chosen after round 2, used in rounds 3 and 4
    assert relaxed and all(i not in strat.history[2]["synced"] for i in relaxed)
    steps = 2 * math.ceil(24 / 16)                 # two rounds of one epoch over 24 samples in batches of 16
    for i in relaxed:
        key = strat.layers[i].keys[0]
        xs = torch.stack([copies[3][c][key] for c in range(3)])
        # after two rounds of local drift the average is over the clients' own copies, not their last round only
        torch.testing.assert_close(fed.global_state[key], xs.mean(0), rtol=1e-5, atol=1e-6)
        spread = float(((xs - xs.mean(0)) ** 2).reshape(3, -1).sum(1).mean())
        assert strat.d_tot[i] == pytest.approx(spread / steps, rel=1e-3)
        assert strat.d_eff[i] == pytest.approx(spread / steps / xs[0].numel(), rel=1e-3)


def test_ledger_equals_closed_form_sum_of_layer_syncs():
    asm = _fedlama(clients=3, rounds=7, warmup_rounds=2, phi=2)
    fed, strat = asm.federation, asm.strategy
    s = fed.run()
    kb = fed.ctx.key_bytes
    per_round = _expected_bytes(strat, kb)
    assert len(per_round) == 7 and min(per_round) < max(per_round)
    by = fed.ledger.by("client", "direction")
    w = fed.ctx.model_bytes
    for c in range(3):
        assert by[(c, "up")] == sum(per_round)
        assert by[(c, "down")] == w + sum(per_round)          # w^0 once, then exactly what was averaged
    # per layer: syncs_l * |l| (what the official code counts as num_comms)
    up_by_module = fed.ledger.by("direction", "module")
    expect = defaultdict(int)
    for i, lay in enumerate(strat.layers):
        for key in lay.keys:
            expect[fed.key_module[key]] += 3 * strat.syncs[i] * kb[key]
    for key, owners in strat.follows.items():
        n_sync = sum(1 for row in strat.history if not owners or set(owners) & set(row["synced"]))
        expect[fed.key_module[key]] += 3 * n_sync * kb[key]
    assert {m: up_by_module[("up", m)] for m in expect} == dict(expect)
    est = strat.estimate_cost(fed.ctx)
    assert not est.exact and est.low <= s["bytes_total"] <= est.high


def test_module_granularity_keeps_whole_modules_local():
    asm = _fedlama(rounds=3, granularity="module")
    fed, strat = asm.federation, asm.strategy
    fed.run()
    assert [lay.name for lay in strat.layers] == list(fed.ctx.modules)
    relaxed = [strat.layers[i].name for i, k in enumerate(strat.intervals) if k == 2]
    assert relaxed
    round3 = {r.module for r in fed.ledger.rows if r.round == 2}
    assert round3 == set(fed.ctx.modules) - set(relaxed)


def test_resume_reproduces_the_uninterrupted_run(tmp_path):
    flags = {"strategy": "fedlama", "model": "toy", "clients": 3, "rounds": 5, "seed": 3, "eval_every": 0,
             "out": str(tmp_path)}
    extra = {"phi": 2, "warmup_rounds": 0, "samples_per_client": 24}
    full, _ = start_run(resolve_config(flags, extra, None))
    full.federation.run()
    part, run_dir = start_run(resolve_config(dict(flags, rounds=3), extra, None))
    part.federation.run()
    resumed, _ = resume_run(run_dir, {"rounds": 5}, {})
    resumed.federation.run()
    assert states_equal(full.federation.global_state, resumed.federation.global_state)
    assert resumed.strategy.history == full.strategy.history
    a, b = full.transport.client_states(), resumed.transport.client_states()
    assert all(states_equal(a[c], b[c], list(full.federation.key_module)) for c in a)


def test_sampled_cohorts_stay_fixed_within_a_block_and_newcomers_catch_up():
    asm = toy_federation("fedlama", clients=5, rounds=6, extra={"phi": 2, "clients_per_round": 2})
    fed, strat = asm.federation, asm.strategy
    fed.run()
    cohorts = [set(row["cohort"]) for row in strat.history]
    assert all(len(c) == 2 for c in cohorts)
    assert cohorts[0] == cohorts[1] and cohorts[2] == cohorts[3] and cohorts[4] == cohorts[5]
    assert len({frozenset(c) for c in cohorts}) > 1, "seeded sampling should change the cohort between blocks"
    w = fed.ctx.model_bytes                        # warm-up covers the run: every round syncs the whole model
    down = fed.ledger.by("round", "direction", "client")
    up = fed.ledger.by("round", "direction", "client")
    for r, cohort in enumerate(cohorts):
        newcomers = cohort - (cohorts[r - 1] if r else set())
        for c in range(5):
            if c in cohort:
                assert up[(r, "up", c)] == w
                assert down[(r, "down", c)] == w + (w if c in newcomers else 0), (r, c)
            else:
                assert (r, "down", c) not in down and (r, "up", c) not in up
    phases = [(ln["round"], ln["phase"]) for ln in fed.metrics_lines if ln["type"] == "phase"]
    for b in (1, 2):
        fresh = cohorts[2 * b] - cohorts[2 * b - 1]
        partial_change = fresh and fresh != cohorts[2 * b]
        assert ((2 * b, "catchup") in phases) == bool(partial_change)


# -- CLI ------------------------------------------------------------------------------------------------------------------
def _cli(modfl_bin, *args):
    return subprocess.run([modfl_bin, *args], capture_output=True, text=True, timeout=300, env=dict(os.environ))


@pytest.mark.parametrize("flag, value", [("--phi", "1"), ("--tau-prime", "0"), ("--warmup-rounds", "-1")])
def test_cli_rejects_bad_fedlama_values(modfl_bin, tmp_path, flag, value):
    r = _cli(modfl_bin, "train", "--model", "toy", "--strategy", "fedlama", flag, value, "--out", str(tmp_path))
    assert r.returncode == 2, r.stderr
    msg = r.stderr.strip()
    assert len(msg.splitlines()) == 1 and flag in msg and "Traceback" not in msg
    assert not any(tmp_path.iterdir()), "a rejected config must not leave a run directory"


def test_cli_cost_explains_it_can_only_bound_fedlama(modfl_bin):
    r = _cli(modfl_bin, "cost", "--model", "toy", "--strategy", "fedlama", "--strategy", "t1", "--clients", "4",
             "--rounds", "12", "--json")
    assert r.returncode == 0, r.stderr
    rows = {row["method"]: row for row in json.loads(r.stdout)}
    lama, fedavg = rows["fedlama"], rows["t1"]
    assert lama["exact"] is False and "only be bounded" in lama["note"]
    assert 0 < lama["bytes_low"] < lama["bytes_high"] <= fedavg["bytes_low"]


def test_buffers_local_never_moves_norm_statistics_and_follow_moves_them():
    from modfl.strategies.fedlama import is_norm_statistic

    for mode in ("follow", "local"):
        asm = _fedlama(rounds=3, buffers=mode)
        asm.federation.run()
        strat = asm.strategy
        stats = [k for k in asm.federation.ctx.key_bytes if is_norm_statistic(k)]
        assert stats                                      # the toy model's BatchNorm running_mean / running_var
        every_layer = strat.sync_keys(range(len(strat.layers)))
        states = asm.transport.client_states()
        if mode == "local":
            # never averaged: each client keeps the statistics of its own data
            assert not set(stats) & set(every_layer)
            assert all(not torch.equal(states[0][k], states[1][k]) for k in stats)
        else:
            # they travel with their layer; round 0 syncs every layer, so right after it clients agree
            assert set(stats) <= set(every_layer)


def test_relax_bias_norm_makes_biases_eligible_for_longer_intervals():
    off = _fedlama(rounds=3).strategy
    on = _fedlama(rounds=3, relax_bias_norm=True)
    on.federation.run()
    strat = on.strategy
    biases = [i for i, lay in enumerate(strat.layers) if lay.keys[0].endswith(".bias")]
    assert biases and not any(off.eligible()[i] for i in biases)       # official: never relaxed
    assert all(strat.eligible())
    # with every layer eligible, the cut-off relaxes some bias to phi in this run
    assert any(strat.intervals[i] == strat.phi for i in biases)
