"""Aggregation rules in whole runs on the memory engine (docs/architecture.md, "Robust aggregation"): the default is
the run it always was (identity hash included), every rule composes with two-phase rounds, FedLAMA's per-tensor
syncs and codecs, a run with a rule is bitwise reproducible and resumes bitwise, and a rule that cannot aggregate a
phase is refused before anything is trained."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from fedutil import toy_federation
from modfl.core.aggregator import AggregatorError
from modfl.core.rundir import config_hash
from modfl.session import identity, resolve_config

STRATS = {"fedavg": {}, "adaptive": {"zeta": 1}, "fedlama": {}}


def _final(strategy, rounds=2, **run):
    asm = toy_federation(strategy, rounds=rounds, extra=STRATS[strategy], clients=5, **run)
    asm.federation.run()
    return asm.federation


def test_the_mean_keeps_the_identity_and_the_run():
    flags = {"model": "toy", "strategy": "fedavg", "clients": 4}
    plain = resolve_config(flags, {"samples_per_client": 24}, None)
    named = resolve_config({**flags, "aggregate": "mean"}, {"samples_per_client": 24}, None)
    assert plain["aggregate"] == {"rule": "mean"} and "aggregate" not in identity(plain)
    assert config_hash(identity(plain)) == config_hash(identity(named))
    other = resolve_config({**flags, "aggregate": "median"}, {"samples_per_client": 24}, None)
    assert config_hash(identity(other)) != config_hash(identity(plain))


@pytest.mark.parametrize("strategy", list(STRATS))
@pytest.mark.parametrize("rule", ["median", "trimmed:0.2", "krum:1", "clip:0.05", "clip:median*1:module"])
def test_every_rule_composes_with_every_strategy_and_is_reproducible(strategy, rule):
    a, b = _final(strategy, aggregate=rule), _final(strategy, aggregate=rule)
    assert all(torch.equal(a.global_state[k], b.global_state[k]) for k in a.global_state)
    mean = _final(strategy)
    assert any(not torch.equal(a.global_state[k], mean.global_state[k]) for k in a.global_state)
    phases = [ln for ln in a.metrics_lines if ln["type"] == "phase" and ln["uploaded"]]
    assert phases and all("aggregate" in ln for ln in phases)
    assert a.summary()["aggregate"] == rule and mean.summary()["aggregate"] == "mean"
    assert all("aggregate" not in ln for ln in mean.metrics_lines)


def test_a_rule_composes_with_codecs():
    fed = _final("adaptive", aggregate="trimmed:0.2", codec="int8", down_codec="fp16")
    assert all(torch.isfinite(v).all() for v in fed.global_state.values())


def test_krum_with_too_few_clients_is_refused_before_training():
    asm = toy_federation("fedavg", rounds=1, clients=4, aggregate="krum:1")
    with pytest.raises(AggregatorError, match="needs at least 5 participants"):
        asm.federation.check_first_phase()


def test_a_resumed_run_with_a_held_rule_is_bitwise(tmp_path):
    from modfl.session import finish_run, launch, resume_run
    cfg = resolve_config({"model": "toy", "strategy": "adaptive", "clients": 5, "rounds": 3, "eval_every": 0,
                          "aggregate": "clip:median*2", "out": str(tmp_path)}, {"samples_per_client": 24, "zeta": 1},
                         None)
    asm, d_full = launch(cfg)
    asm.federation.run()
    finish_run(asm, d_full)
    short = dict(cfg, run=dict(cfg["run"], rounds=2, name="short"))
    asm, d = launch(short)
    asm.federation.run()
    finish_run(asm, d)
    asm, d = resume_run(d, {"rounds": 3}, {})
    asm.federation.run()
    full = toy_federation("adaptive", rounds=3, clients=5, extra=STRATS["adaptive"], aggregate="clip:median*2")
    full.federation.run()
    assert all(torch.equal(asm.federation.global_state[k], full.federation.global_state[k])
               for k in full.federation.global_state)


# -- the command line and the config file ------------------------------------------------------------------------------

TOY = ["train", "--model", "toy", "--strategy", "fedavg", "--rounds", "1", "--clients", "5", "--samples-per-client",
       "24", "--eval-every", "0", "--json"]


def test_train_aggregate_flag_and_table_give_the_same_run(capsys, tmp_path):
    import json

    from cliutil import main
    code, out, err = main(capsys, *TOY, "--aggregate", "trimmed:0.2", "--out", str(tmp_path / "a"))
    assert code == 0, err
    run = Path(json.loads(out)["run_dir"])
    assert json.loads((run / "summary.json").read_text())["aggregate"] == "trimmed:0.2"
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [ln["aggregate"] for ln in lines if ln["type"] == "phase"] == [{"rule": "trimmed:0.2",
                                                                          "trimmed_per_side": 1}]
    assert 'rule = "trimmed:0.2"' in (run / "config.toml").read_text()
    code, out, err = main(capsys, "train", "--config", str(run / "config.toml"), "--json", "--out",
                          str(tmp_path / "b"), "--name", "again")
    assert code == 0, err
    again = Path(json.loads(out)["run_dir"])
    from safetensors.torch import load_file
    a, b = load_file(str(run / "final.safetensors")), load_file(str(again / "final.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    code, _, err = main(capsys, "train", "--resume", str(run), "--aggregate", "median")
    assert code == 2 and "--aggregate cannot change when resuming" in err and "Traceback" not in err, err


@pytest.mark.parametrize("args,msg", [(["--aggregate", "trimmed:0.7"], "0 <= B < 0.5"),
                                      (["--aggregate", "krum:2"], "needs at least 7 participants"),
                                      (["--aggregate", "avg"], "unknown aggregator 'avg'")])
def test_a_bad_rule_is_one_line_and_writes_nothing(capsys, tmp_path, args, msg):
    from cliutil import main
    code, _, err = main(capsys, *TOY, *args, "--out", str(tmp_path))
    assert code != 0 and msg in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not any(tmp_path.iterdir())


# -- an attacker among the clients (issue 26) ---------------------------------------------------------------------------

class _Attacker:
    """Wraps a transport: client 0's update, as it arrives, times `scale` (finite, well-formed, poisoned)."""

    def __init__(self, inner, scale):
        self.inner, self.scale = inner, scale

    def run_phase(self, work):
        from modfl.core.transport import Reply
        for r in self.inner.run_phase(work):
            if r.client_id == 0:
                r = Reply(r.client_id, r.num_samples, {k: v * self.scale for k, v in r.update.items()}, r.seconds,
                          r.metrics)
            yield r

    def __getattr__(self, name):
        return getattr(self.inner, name)


def _attacked(rule, scale, rounds=3):
    asm = toy_federation("fedavg", rounds=rounds, clients=5, **({} if rule == "mean" else {"aggregate": rule}))
    fed = asm.federation
    if scale is not None:
        fed.transport = _Attacker(fed.transport, scale)
    fed.run()
    return fed


def _dist(a, b):
    return sum(float((a[k].double() - b[k].double()).square().sum()) for k in a if a[k].is_floating_point()) ** 0.5


def test_one_attacker_breaks_the_mean():
    clean = _attacked("mean", None)
    hit = _attacked("mean", -1e3)
    assert hit.state.last_eval["test/mse"] > 1e4 * clean.state.last_eval["test/mse"]
    from modfl.core.accumulator import UpdateRejected
    with pytest.raises(UpdateRejected, match="values too large"):
        _attacked("mean", 1e6)     # the x1e6 model's next updates overflow: the run cannot go on


@pytest.mark.parametrize("rule", ["median", "trimmed:0.2", "clip:median*2", "krum:1"])
@pytest.mark.parametrize("scale", [1e6, -1e3, -1.0])
def test_robust_rules_stay_with_the_clean_run(rule, scale):
    clean = _attacked("mean", None)
    w0 = toy_federation("fedavg", rounds=0, clients=5).federation.global_state
    hit = _attacked(rule, scale)
    # the attacked run ends closer to the clean run than the clean run moved from the initial model, and scores
    # within 2 % of its mse (measured: 0.03 % to 0.9 %; the mean's is 1.5e8 times the clean one at x -1e3)
    assert _dist(hit.global_state, clean.global_state) < 0.7 * _dist(clean.global_state, w0)
    assert hit.state.last_eval["test/mse"] == pytest.approx(clean.state.last_eval["test/mse"], rel=0.02)
