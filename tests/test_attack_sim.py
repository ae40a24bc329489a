"""Simulated hostile clients as an experiment knob (`--attack KIND --attackers N`, `[attack]`; core/attack.py): the
attacker's upload is its honest one transformed, exactly what a transport-level attacker would deliver; the knob is
part of the run's identity, refused outside the in-memory engine, and a suite method can set it."""

from __future__ import annotations

import pytest
import torch

from cliutil import main  # noqa: E402
from fedutil import toy_federation
from modfl.core.attack import parse_attack
from modfl.core.rundir import config_hash
from modfl.errors import ConfigError
from modfl.session import identity
from test_aggregate_runs import _attacked, _dist


@pytest.mark.parametrize("text,kind,factor", [("scale:1e6", "scale", 1e6), ("signflip", "signflip", 1.0),
                                              ("signflip:10", "signflip", 10.0), ("none", "none", 1.0)])
def test_the_attack_forms(text, kind, factor):
    a = parse_attack(text, 2)
    assert (a.kind, a.factor) == (kind, factor)
    assert a.hostile(0) == a.hostile(1) == a.active and not a.hostile(2)
    u = {"w": torch.tensor([1.0, -2.0]), "n": torch.tensor([3])}
    if a.active:
        got = a.apply(u)
        assert torch.equal(got["w"], u["w"] * (factor if kind == "scale" else -factor))
        assert torch.equal(got["n"], u["n"])          # integer buffers are not averaged: left alone


@pytest.mark.parametrize("text,msg", [("scale", "needs its factor"), ("zip:2", "unknown attack"),
                                      ("scale:x", "must be a number"), ("signflip:-1", "finite and > 0"),
                                      ("scale:inf", "finite and > 0"), ("none:3", "takes no argument")])
def test_bad_attacks_are_one_line(text, msg):
    with pytest.raises(ConfigError, match=msg):
        parse_attack(text)


@pytest.mark.parametrize("rule,scale", [("mean", -1e3), ("median", 1e6), ("krum:1", -1.0)])
def test_the_knob_delivers_exactly_what_a_transport_level_attacker_does(rule, scale):
    """Client 0 training honestly and sending `scale` x its update, bitwise the run whose transport scaled it."""
    kind = f"scale:{scale:g}" if scale > 0 else f"signflip:{-scale:g}"
    knob = toy_federation("fedavg", rounds=3, clients=5, attack=kind, attackers=1,
                          **({} if rule == "mean" else {"aggregate": rule})).federation
    knob.run()
    wrapped = _attacked(rule, scale)
    assert all(torch.equal(knob.global_state[k], wrapped.global_state[k]) for k in knob.global_state)
    assert knob.summary()["attack"] == {"kind": kind, "attackers": 1}


def test_the_attack_is_part_of_the_identity_only_when_set():
    plain = toy_federation("fedavg", rounds=1).config
    none = toy_federation("fedavg", rounds=1, attack="none").config
    hit = toy_federation("fedavg", rounds=1, attack="signflip:10").config
    assert "attack" not in identity(plain) and identity(plain) == identity(none)
    assert config_hash(identity(hit)) != config_hash(identity(plain))


def test_two_attackers_move_the_robust_rule_less_than_the_mean():
    clean = _attacked("mean", None)
    mean = toy_federation("fedavg", rounds=3, clients=5, attack="signflip:10", attackers=2).federation
    median = toy_federation("fedavg", rounds=3, clients=5, attack="signflip:10", attackers=2,
                            aggregate="median").federation
    mean.run()
    median.run()
    assert _dist(median.global_state, clean.global_state) < 0.2 * _dist(mean.global_state, clean.global_state)


@pytest.mark.parametrize("args,msg", [
    (["--attack", "scale:2", "--transport", "filedrop"], "in the in-memory engine only"),
    (["--attack", "signflip", "--attackers", "3"], "leaves no honest client among the 3"),
    (["--attack", "scale"], "needs its factor"),
])
def test_cli_refusals_are_one_line_and_write_nothing(capsys, tmp_path, args, msg):
    code, _, err = main(capsys, "train", "--model", "toy", "--clients", "3", "--rounds", "1", "--out", str(tmp_path),
                        *args)
    assert code == 2 and msg in err and "Traceback" not in err, err
    assert not any(tmp_path.iterdir())


def test_a_suite_method_sets_the_attack(tmp_path):
    from modfl.experiments.suite import load_suite
    path = tmp_path / "s.toml"
    path.write_text('name = "s"\nseeds = [0]\nmethods = ["t1", "t1-hit"]\n[run]\nclients = 3\nrounds = 1\n'
                    '[model]\nname = "toy"\n[method.t1-hit]\nstrategy = "fedavg"\nparams = { tau = 1 }\n'
                    'attack = { kind = "signflip:10", attackers = 1 }\naggregate = { rule = "median" }\n')
    runs = {r.method: r.config for r in load_suite(path).plan(tmp_path / "out")}
    assert "attack" not in runs["t1"] and runs["t1-hit"]["attack"] == {"kind": "signflip:10", "attackers": 1}


def test_attackers_without_an_attack_are_refused():
    with pytest.raises(ConfigError, match="--attackers 3 needs --attack"):
        toy_federation("fedavg", rounds=1, attackers=3)


def test_on_value_uploads_the_attack_scales_the_change_not_the_weights():
    """FedLAMA's syncs upload values: the attacker sends base + F (values - base), so -1 x is the change turned
    around, not the weights negated (which would be a different, far larger attack)."""
    from modfl.core.attack import Attack
    base = {"w": torch.tensor([1.0, 2.0])}
    values = {"w": torch.tensor([1.5, 1.0])}
    assert Attack("signflip", 1.0).apply(values, base)["w"].tolist() == [0.5, 3.0]
    assert Attack("scale", 3.0).apply(values, base)["w"].tolist() == [2.5, -1.0]
    hit = toy_federation("fedlama", rounds=2, clients=5, attack="signflip:1", attackers=1,
                         extra={"warmup_rounds": 0}).federation
    hit.run()
    assert all(bool(torch.isfinite(v).all()) for v in hit.global_state.values() if v.is_floating_point())
