"""`modfl.train(config)` is the documented Python entry point: it writes exactly the run directory the CLI writes."""

import csv
import json
import subprocess
from pathlib import Path

import pytest
from safetensors.torch import load_file

import modfl
from modfl.errors import ConfigError


def _config(out: Path, name: str) -> dict:
    return {"run": {"name": name, "rounds": 2, "clients": 3, "out": str(out), "seed": 3},
            "model": {"name": "toy"}, "strategy": {"name": "adaptive", "zeta": 2},
            "task": {"name": "toy", "samples_per_client": 24}}


def _tensors(path: Path) -> dict:
    return load_file(str(path))


def test_api_and_cli_give_identical_run_directories(modfl_bin, tmp_path):
    summary = modfl.train(_config(tmp_path / "api", "same"))
    api_dir = Path(summary["run_dir"])
    for f in ("config.toml", "metrics.jsonl", "ledger.csv", "final.safetensors", "summary.json",
              "checkpoints/latest.json", "plots/similarity.png"):
        assert (api_dir / f).exists(), f
    assert json.loads((api_dir / "summary.json").read_text()) == summary
    # the CLI re-runs the API's resolved config.toml; only [run] out differs
    r = subprocess.run([modfl_bin, "train", "--config", str(api_dir / "config.toml"), "--out", str(tmp_path / "cli"),
                        "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    cli_dir = Path(json.loads(r.stdout)["run_dir"])
    a, b = _tensors(api_dir / "final.safetensors"), _tensors(cli_dir / "final.safetensors")
    assert a.keys() == b.keys() and all((a[k] == b[k]).all() for k in a)
    assert (api_dir / "ledger.csv").read_text() == (cli_dir / "ledger.csv").read_text()
    rows = list(csv.DictReader((api_dir / "ledger.csv").open()))
    assert sum(int(r["bytes"]) for r in rows) == summary["bytes_total"] > 0
    drop = ("wall_s", "compute_s")
    strip = lambda ln: {k: v for k, v in ln.items() if k not in drop}  # noqa: E731 - times differ run to run
    ma = [strip(json.loads(x)) for x in (api_dir / "metrics.jsonl").read_text().splitlines()]
    mb = [strip(json.loads(x)) for x in (cli_dir / "metrics.jsonl").read_text().splitlines()]
    assert ma == mb
    # and the API accepts the TOML path as well
    again = modfl.train(str(api_dir / "config.toml"))
    c = _tensors(Path(again["run_dir"]) / "final.safetensors")
    assert all((a[k] == c[k]).all() for k in a)


def test_api_refuses_bad_configs_with_one_line_errors(tmp_path):
    with pytest.raises(ConfigError, match="unknown section"):
        modfl.train({"runn": {}})
    bad = _config(tmp_path, "x")
    bad["strategy"]["zeta"] = 0
    with pytest.raises(ConfigError, match="--zeta must be >= 1"):
        modfl.train(bad)
    assert not (tmp_path / "x").exists() and not list(tmp_path.glob("*x*"))
