import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from safetensors.torch import load_file


def run(modfl_bin, *args, env=None, timeout=300):
    e = dict(os.environ, **(env or {}))
    return subprocess.run([modfl_bin, *args], capture_output=True, text=True, timeout=timeout, env=e)


@pytest.mark.slow
def test_train_toy_adaptive_writes_run_dir(modfl_bin, tmp_path):
    r = run(modfl_bin, "train", "--model", "toy", "--strategy", "adaptive", "--zeta", "2", "--rounds", "3",
            "--out", str(tmp_path), "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    d = Path(summary["run_dir"])
    for f in ("config.toml", "metrics.jsonl", "ledger.csv", "final.safetensors", "summary.json",
              "checkpoints/latest.json", "plots/similarity.png", "plots/metric_vs_gb.png", "plots/bytes_per_round.png"):
        assert (d / f).exists(), f
    assert summary["strategy"] == "a2" and summary["rounds_completed"] == 3 and summary["bytes_total"] > 0
    lines = [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines()]
    assert [ln["phase"] for ln in lines if ln["type"] == "phase"] == ["full", "partial"] * 3
    # the resolved config re-runs as is
    r2 = run(modfl_bin, "train", "--config", str(d / "config.toml"), "--out", str(tmp_path), "--json")
    assert r2.returncode == 0, r2.stderr
    s2 = json.loads(r2.stdout)
    a = load_file(str(d / "final.safetensors"))
    b = load_file(str(Path(s2["run_dir"]) / "final.safetensors"))
    assert all((a[k] == b[k]).all() for k in a), "same config and seed must reproduce the same model"


@pytest.mark.slow
def test_kill_and_resume_is_bitwise_identical(modfl_bin, tmp_path):
    args = ["train", "--model", "toy", "--strategy", "adaptive", "--zeta", "2", "--rounds", "6", "--clients", "6",
            "--samples-per-client", "400", "--seed", "7", "--eval-every", "0"]
    ref = run(modfl_bin, *args, "--out", str(tmp_path / "ref"), "--json")
    assert ref.returncode == 0, ref.stderr
    ref_dir = Path(json.loads(ref.stdout)["run_dir"])

    proc = subprocess.Popen([modfl_bin, *args, "--out", str(tmp_path / "killed"), "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=dict(os.environ))
    deadline = time.time() + 240
    killed_dir = None
    while time.time() < deadline and proc.poll() is None:
        found = list((tmp_path / "killed").glob("*/checkpoints/latest.json"))
        if found and json.loads(found[0].read_text() or "{}").get("round", -1) >= 1:
            killed_dir = found[0].parent.parent
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.02)
    proc.wait()
    assert killed_dir is not None, "run finished before it could be killed"
    assert not (killed_dir / "summary.json").exists()

    res = run(modfl_bin, "train", "--resume", str(killed_dir), "--json")
    assert res.returncode == 0, res.stderr
    a = load_file(str(ref_dir / "final.safetensors"))
    b = load_file(str(killed_dir / "final.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        assert (a[k] == b[k]).all(), f"{k} differs after resume"
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (ref_dir, killed_dir))
    assert sa["bytes_total"] == sb["bytes_total"]
    assert (ref_dir / "ledger.csv").read_text() == (killed_dir / "ledger.csv").read_text()
    phases = [json.loads(x) for x in (killed_dir / "metrics.jsonl").read_text().splitlines()]
    assert len([p for p in phases if p["type"] == "phase"]) == 12


BAD = [
    (["--strategy", "fedsgd"], "unknown strategy 'fedsgd'; known strategies: adaptive"),
    (["--model", "resnet"], "unknown model 'resnet'; known models:"),
    (["--strategy", "adaptive", "--zeta", "9"], "zeta must be in 1..5"),
    (["--strategy", "static", "--modules", "cls,boo"], "unknown module 'cls'"),
    (["--strategy", "static", "--modules", "7"], "module index 7 is out of range"),
    (["--rounds", "-1"], "--rounds must be >= 0"),
    (["--phi", "2"], "unknown option --phi"),
    (["--preset", "huge"], "unknown preset 'huge'"),
    (["--strategy", "adaptive", "--zeta", "two"], "--zeta"),
]


@pytest.mark.parametrize("args,msg", BAD)
def test_bad_input_one_line_exit_2(modfl_bin, tmp_path, args, msg):
    r = run(modfl_bin, "train", "--model", "toy", *args, "--out", str(tmp_path)) if "--model" not in args else \
        run(modfl_bin, "train", *args, "--out", str(tmp_path))
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    assert msg in r.stderr.replace("\n", " ") or msg in r.stderr
    assert not list(tmp_path.glob("*")), "a failed start must not leave a run directory"


@pytest.mark.slow
def test_config_file_errors(modfl_bin, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[run]\nrounds = 2\nroundz = 3\n[model]\nname = "toy"\n')
    r = run(modfl_bin, "train", "--config", str(cfg), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "unknown parameter(s) roundz" in r.stderr and "Traceback" not in r.stderr
    cfg.write_text('[runs]\nrounds = 2\n')
    r = run(modfl_bin, "train", "--config", str(cfg))
    assert r.returncode == 2 and "unknown section(s) runs" in r.stderr
    cfg.write_text('[run\nrounds = 2\n')
    r = run(modfl_bin, "train", "--config", str(cfg))
    assert r.returncode == 2 and "not valid TOML" in r.stderr
    r = run(modfl_bin, "train", "--config", str(tmp_path / "missing.toml"))
    assert r.returncode == 2 and "does not exist" in r.stderr


@pytest.mark.slow
def test_resume_refuses_other_model_or_strategy(modfl_bin, tmp_path):
    r = run(modfl_bin, "train", "--model", "toy", "--strategy", "fedavg", "--rounds", "1", "--clients", "2",
            "--out", str(tmp_path), "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)["run_dir"]
    r = run(modfl_bin, "train", "--resume", d, "--strategy", "adaptive")
    assert r.returncode == 2 and "used strategy 'fedavg', not 'adaptive'" in r.stderr and "Traceback" not in r.stderr
    r = run(modfl_bin, "train", "--resume", d, "--model", "other")
    assert r.returncode == 2 and "used model 'toy'" in r.stderr
    r = run(modfl_bin, "train", "--resume", d, "--clients", "5")
    assert r.returncode == 2 and "--clients cannot change when resuming" in r.stderr
    r = run(modfl_bin, "train", "--resume", str(tmp_path / "nope"))
    assert r.returncode == 2 and "no config.toml" in r.stderr
    # extending a finished run by more rounds is allowed
    r = run(modfl_bin, "train", "--resume", d, "--rounds", "2", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["rounds_completed"] == 2


@pytest.mark.slow
def test_help_lists_plugin_options(modfl_bin):
    r = run(modfl_bin, "train", "--strategy", "adaptive", "--model", "toy", "--help")
    assert r.returncode == 0
    assert "--zeta" in r.stdout and "--tau1" in r.stdout and "--samples-per-client" in r.stdout
    # the default model is EconomicGrasp on the GPD task
    r = run(modfl_bin, "train", "--strategy", "fedlama", "--help")
    assert r.returncode == 0
    assert "--phi" in r.stdout and "--synth-preset" in r.stdout and "--label-distance" in r.stdout


@pytest.mark.slow
def test_models_cost_plugins_commands(modfl_bin):
    r = run(modfl_bin, "models", "toy", "--json")
    assert r.returncode == 0
    info = json.loads(r.stdout)
    assert [m["module"] for m in info["modules"]] == ["encoder", "context", "fusion", "cls_head", "reg_head"]
    r = run(modfl_bin, "cost", "--model", "toy", "--clients", "20", "--rounds", "10", "--json")
    assert r.returncode == 0, r.stderr
    rows = {x["method"]: x for x in json.loads(r.stdout)}
    w = info["total"]["bytes"]
    assert rows["t1"]["bytes_low"] == 20 * w * 21
    assert rows["iso"]["bytes_low"] == 0
    m35 = sum(m["bytes"] for m in info["modules"] if m["index"] in (3, 5))
    assert rows["m35"]["bytes_low"] == 2 * 20 * 10 * (w + m35) + 20 * w
    assert not rows["a2"]["exact"]
    r = run(modfl_bin, "plugins", "--json")
    assert r.returncode == 0
    names = {(p["group"], p["name"]) for p in json.loads(r.stdout)}
    assert {("strategies", "fedavg"), ("strategies", "adaptive"), ("models", "toy"), ("transports", "memory")} <= names
    r = run(modfl_bin, "models", "nope")
    assert r.returncode == 2 and "unknown model 'nope'" in r.stderr
