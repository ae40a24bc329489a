"""User-level DP-FedAvg (docs/architecture.md, "Differential privacy"): clipping exact, the noise's standard deviation
within a statistical bound over many draws with a fixed seed, the accountant's epsilon the library's own for the same
mechanism, runs bitwise reproducible and resumed bitwise, --target-epsilon stopping before it would be exceeded."""

from __future__ import annotations

import math

import pytest
import torch

from fedutil import toy_federation
from modfl.core.privacy import CentralDP, PrivacySpec, add_noise, clip_whole
from modfl.errors import ConfigError
from modfl.privacy.accountant import epsilon
from modfl.session import resolve_config

dp_accounting = pytest.importorskip("dp_accounting")

TEMPLATE = {"a.w": torch.zeros(40, 2048), "a.b": torch.zeros(7), "b.w": torch.zeros(3, 4)}
MODULES = {"a": ["a.w", "a.b"], "b": ["b.w"]}
KEYS = ["a.w", "a.b", "b.w"]


def _norm(u):
    return math.sqrt(sum(float(v.double().square().sum()) for v in u.values()))


def test_clipping_is_exact_and_keeps_the_direction():
    g = torch.Generator().manual_seed(0)
    u = {k: torch.randn(v.shape, generator=g) for k, v in TEMPLATE.items()}
    c, was = clip_whole(u, KEYS, 2.5)
    assert was and abs(_norm(c) - 2.5) <= 2.5 * 1e-6
    ratio = [float((c[k].double() / u[k].double()).std()) for k in KEYS]
    assert max(ratio) < 1e-6                      # one factor for every coordinate
    same, was = clip_whole(u, KEYS, _norm(u) * 2)
    assert not was and all(same[k] is u[k] for k in KEYS)


def test_noise_has_the_asked_standard_deviation_and_is_seeded():
    n, std = 400_000, 0.37
    t = {"x": torch.zeros(n)}
    add_noise(t, ["x"], std, seed=123)
    x = t["x"].double()
    # the sample std of n normals is within 5 standard errors (std / sqrt(2n)) of std; the mean within 5 std/sqrt(n)
    assert abs(float(x.std()) - std) < 5 * std / math.sqrt(2 * n)
    assert abs(float(x.mean())) < 5 * std / math.sqrt(n)
    again = {"x": torch.zeros(n)}
    add_noise(again, ["x"], std, seed=123)
    other = {"x": torch.zeros(n)}
    add_noise(other, ["x"], std, seed=124)
    assert torch.equal(t["x"], again["x"]) and not torch.equal(t["x"], other["x"])


def test_central_noise_on_the_mean_is_z_c_over_n():
    spec = PrivacySpec(mode="central", noise_multiplier=1.5, clip=0.2)
    draws = []
    for seed in range(40):
        agg = CentralDP(spec, seed, MODULES, TEMPLATE, similarity=True, similarity_keys=None)
        for cid in range(4):
            agg.add(cid, 10, {k: torch.zeros(v.shape) for k, v in TEMPLATE.items()})
        res = agg.finalize()
        draws.append(torch.cat([res.update[k].reshape(-1) for k in KEYS]).double())
    x = torch.stack(draws)
    want = 1.5 * 0.2 / 4
    assert abs(float(x.std()) - want) < 5 * want / math.sqrt(2 * x.numel())
    assert res.key_sq_norm_weighted == res.key_sq_norm_mean          # no spread released


def test_central_clips_each_update_before_the_sum():
    spec = PrivacySpec(mode="central", noise_multiplier=1e-12, clip=1.0)     # ~no noise: the sum is visible
    agg = CentralDP(spec, 0, MODULES, TEMPLATE, similarity=False, similarity_keys=None)
    big = {k: torch.full(v.shape, 3.0) for k, v in TEMPLATE.items()}
    agg.add(0, 5, big)
    agg.add(1, 1, {k: torch.zeros(v.shape) for k, v in TEMPLATE.items()})
    res = agg.finalize()
    assert _norm(res.update) == pytest.approx(0.5, rel=1e-6) and res.info["clipped"] == [0]
    assert res.weights == {0: 0.5, 1: 0.5}                                   # uniform: sensitivity C per client


@pytest.mark.parametrize("z,k", [(0.8, 1), (1.1, 7), (4.0, 40)])
def test_epsilon_is_the_librarys_for_the_same_mechanism(z, k):
    acc = dp_accounting.rdp.RdpAccountant()
    for _ in range(k):
        acc.compose(dp_accounting.GaussianDpEvent(z))
    assert epsilon(z, k, 1e-5) == pytest.approx(acc.get_epsilon(1e-5), rel=1e-9)
    assert epsilon(z, 0, 1e-5) == 0.0


def _run(strategy="fedavg", rounds=3, extra=None, **run):
    asm = toy_federation(strategy, rounds=rounds, clients=4, extra=extra, **run)
    asm.federation.run()
    return asm.federation


@pytest.mark.parametrize("mode", ["central", "local"])
def test_a_dp_run_is_bitwise_reproducible_and_reports_epsilon_every_phase(mode):
    kw = dict(dp=mode, noise_multiplier=1.2, clip=0.05, delta=1e-5)
    a, b = _run(**kw), _run(**kw)
    assert all(torch.equal(a.global_state[k], b.global_state[k]) for k in a.global_state)
    plain = _run()
    assert any(not torch.equal(a.global_state[k], plain.global_state[k]) for k in a.global_state)
    phases = [ln for ln in a.metrics_lines if ln["type"] == "phase"]
    # fedavg measures S_m every round: central DP releases the update sum and the S_m sums; local noise is on the
    # uploads, so S_m is post-processing
    per = 2 if mode == "central" else 1
    assert [ln["dp_releases"] for ln in phases] == [per, 2 * per, 3 * per]
    assert [ln["epsilon"] for ln in phases] == [epsilon(1.2, k * per, 1e-5) for k in (1, 2, 3)]
    s = a.summary()["privacy"]
    assert s["mode"] == mode and s["releases"] == 3 * per and s["epsilon"] == epsilon(1.2, 3 * per, 1e-5)
    assert plain.summary()["privacy"] is None and all("epsilon" not in ln for ln in plain.metrics_lines)


def test_central_counts_the_similarity_release_of_two_phase_rounds():
    fed = _run("adaptive", rounds=2, extra={"zeta": 1}, dp="central", noise_multiplier=2.0, clip=0.05)
    phases = [ln for ln in fed.metrics_lines if ln["type"] == "phase"]
    # phase full: the update and the S_m sums; phase partial: its update (S_m not measured there)
    assert [ln["phase"] for ln in phases] == ["full", "partial", "full", "partial"]
    assert [ln["dp_releases"] for ln in phases] == [2, 3, 5, 6]
    assert all(s is None or -1 <= s <= 1 for s in phases[0]["similarity"].values())


def test_target_epsilon_stops_before_it_would_be_exceeded():
    target = (epsilon(1.0, 2, 1e-5) + epsilon(1.0, 3, 1e-5)) / 2
    fed = _run(rounds=5, dp="local", noise_multiplier=1.0, clip=0.05, target_epsilon=target)
    assert fed.state.next_round == 2 and fed.state.stopped.startswith("privacy: round 2 phase")
    assert fed.summary()["privacy"]["epsilon"] <= target


@pytest.mark.parametrize("mode", ["central", "local"])
def test_a_resumed_dp_run_is_bitwise(tmp_path, mode):
    from modfl.session import launch, resume_run
    flags = {"model": "toy", "strategy": "fedavg", "clients": 4, "rounds": 2, "eval_every": 0, "out": str(tmp_path),
             "dp": mode, "noise_multiplier": 1.0, "clip": 0.05, "name": "short"}
    asm, d = launch(resolve_config(flags, {"samples_per_client": 24}, None))
    asm.federation.run()
    asm.federation._checkpoint(1)
    from modfl.core.locks import unlock_dir
    unlock_dir(d)
    asm, d = resume_run(d, {"rounds": 4}, {})
    asm.federation.run()
    full = _run(rounds=4, dp=mode, noise_multiplier=1.0, clip=0.05)
    assert all(torch.equal(asm.federation.global_state[k], full.global_state[k]) for k in full.global_state)
    assert asm.federation.summary()["privacy"] == full.summary()["privacy"]
    assert full.summary()["privacy"]["releases"] == (8 if mode == "central" else 4)


@pytest.mark.parametrize("flags,msg", [({"dp": "central", "aggregate": "median"}, "drop --aggregate"),
                                       ({"dp": "public"}, "give central"),
                                       ({"dp": "central", "noise_multiplier": 0.0}, "--noise-multiplier z > 0"),
                                       ({"target_epsilon": 3.0}, "--target-epsilon needs --dp")])
def test_bad_privacy_settings_are_one_line(flags, msg):
    with pytest.raises(ConfigError) as e:
        resolve_config({"model": "toy", "strategy": "fedavg", "clients": 4, **flags}, {"samples_per_client": 24}, None)
    assert msg in str(e.value) and "\n" not in str(e.value)


def test_local_dp_refuses_value_uploads_before_training():
    asm = toy_federation("fedlama", rounds=2, clients=4, dp="local", noise_multiplier=1.0, clip=0.1)
    from modfl.errors import UserError
    with pytest.raises(UserError, match="uploads values"):
        asm.federation.run()


def test_a_suite_sets_the_rule_and_the_privacy_per_method(tmp_path):
    from modfl.experiments.suite import load_suite, run_config
    p = tmp_path / "s.toml"
    p.write_text('methods = ["t1", "a2"]\nseeds = [0]\n[model]\nname = "toy"\n[aggregate]\nrule = "median"\n'
                 '[method.a2]\nprivacy = { mode = "local", noise_multiplier = 1.0, clip = 0.1 }\n')
    suite = load_suite(p)
    t1, a2 = (run_config(suite.shared, m, 0) for m in suite.methods)
    assert t1["aggregate"] == {"rule": "median"} and "privacy" not in t1
    assert a2["privacy"] == {"mode": "local", "noise_multiplier": 1.0, "clip": 0.1}
    resolve_config({}, {}, None, data={k: v for k, v in a2.items()})      # a config modfl train accepts


def test_cost_predicts_the_runs_releases_and_epsilon(capsys):
    import json

    from cliutil import main
    code, out, err = main(capsys, "cost", "--model", "toy", "--clients", "4", "--rounds", "3", "--strategy", "t1",
                          "--strategy", "a1", "--dp", "central", "--noise-multiplier", "1.2", "--json")
    assert code == 0, err
    rows = {r["method"]: r for r in json.loads(out)}
    run = _run(rounds=3, dp="central", noise_multiplier=1.2, clip=0.05)
    assert rows["t1"]["dp_releases"] == run.summary()["privacy"]["releases"] == 6
    assert rows["t1"]["epsilon"] == run.summary()["privacy"]["epsilon"]
    assert rows["a1"]["dp_releases"] == 9          # per round: full (update + S_m sums) and partial (update)
    code, out, err = main(capsys, "cost", "--model", "toy", "--rounds", "3", "--strategy", "t1", "--dp", "local")
    assert code == 0 and "3 Gaussian releases (--dp local" in out, err


@pytest.mark.parametrize("target,k", [(8.0, 120), (32.0, 90), (1.0, 6)])
def test_the_noise_for_a_target_epsilon_is_the_smallest_that_stays_within_it(target, k):
    from modfl.privacy.accountant import noise_for_epsilon
    z = noise_for_epsilon(target, k, 1e-5)
    assert epsilon(z, k, 1e-5) <= target < epsilon(z - 1e-3, k, 1e-5)    # within 1e-3 of the smallest
    assert round(z, 4) == z                                               # rounded up to what a config holds
    for bad in (0.0, float("inf"), float("nan")):
        with pytest.raises(ConfigError, match="finite number > 0"):
            noise_for_epsilon(bad, k, 1e-5)
    assert noise_for_epsilon(1e9, k, 1e-5) == 1e-3         # a target no noise can miss: the bracket's low end


def test_cost_gives_the_noise_multiplier_that_ends_a_run_at_the_target(capsys):
    import json

    from cliutil import main
    code, out, err = main(capsys, "cost", "--model", "toy", "--clients", "4", "--rounds", "3", "--strategy", "t1",
                          "--dp", "central", "--target-epsilon", "8", "--json")
    assert code == 0, err
    z = json.loads(out)[0]["noise_for_target"]
    run = _run(rounds=3, dp="central", noise_multiplier=z, clip=0.05)
    assert run.summary()["privacy"]["epsilon"] <= 8.0 < epsilon(z * 0.999, 6, 1e-5)
    code, _, err = main(capsys, "cost", "--model", "toy", "--target-epsilon", "8")
    assert code == 2 and "needs --dp central or --dp local" in err and "Traceback" not in err


def test_a_run_the_noise_drives_to_non_finite_values_stops_in_one_line(capsys, tmp_path):
    """z = 1e30: the noised model's next local training meets NaN; the run stops with one line that names the round,
    phase and client and says what to change (errors.TrainingDiverged), not a traceback."""
    from cliutil import main
    code, _, err = main(capsys, "train", "--model", "toy", "--clients", "4", "--rounds", "3", "--dp", "central",
                        "--clip", "1", "--noise-multiplier", "1e30", "--eval-every", "0", "--out", str(tmp_path))
    assert code == 2 and "Traceback" not in err, err
    line = err.strip().splitlines()[-1]
    assert "round 0 phase partial: client 0" in line and "diverged" in line and "--noise-multiplier" in line, line


def test_torchs_own_refusal_of_nan_in_training_is_the_same_one_line():
    from modfl.core.trainer import _finite_loss
    from modfl.errors import TrainingDiverged

    class Sampler(torch.nn.Module):
        def training_loss(self, batch):
            torch.multinomial(torch.tensor([float("nan"), 1.0]), 1)

    with pytest.raises(TrainingDiverged, match="non-finite values .*probability tensor"):
        _finite_loss(Sampler(), None)

    class Broken(torch.nn.Module):
        def training_loss(self, batch):
            raise RuntimeError("cannot infer the shape")   # a bug, not divergence: keeps its traceback

    with pytest.raises(RuntimeError, match="cannot infer the shape"):
        _finite_loss(Broken(), None)


def test_noised_running_variances_are_kept_at_or_above_zero():
    """Central noise of std zC/n lands on BatchNorm's running_var too; one below 0 would make BatchNorm in eval mode
    (evaluation, phase 2's frozen modules) output NaN. The server clamps it to 0 after applying the aggregate
    (statedict.clamp_variances: post-processing, no privacy cost), and the run goes on."""
    run = _run(rounds=2, dp="central", noise_multiplier=50.0, clip=1.0)
    var = {k: v for k, v in run.global_state.items() if k.endswith("running_var")}
    assert var and all(bool((v >= 0).all()) for v in var.values())
    assert any(bool((v == 0).any()) for v in var.values())      # some were pushed below 0 and clamped


def test_without_noise_the_clamp_changes_nothing():
    from modfl.core.statedict import clamp_variances
    state = {"bn.running_var": torch.tensor([0.5, 0.0, 2.0]), "bn.running_mean": torch.tensor([-1.0, 0.0, 1.0])}
    before = {k: v.clone() for k, v in state.items()}
    clamp_variances(state, state)
    assert all(torch.equal(state[k], before[k]) for k in state)
    state["bn.running_var"][0] = -0.25
    clamp_variances(state, ["bn.running_var"])
    assert state["bn.running_var"].tolist() == [0.0, 0.0, 2.0] and torch.equal(state["bn.running_mean"],
                                                                               before["bn.running_mean"])
