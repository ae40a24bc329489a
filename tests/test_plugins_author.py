"""What a plugin author meets: a strategy naming an unknown module is refused before training, `modfl cost` takes the
same plugin options as `modfl train` and agrees with the run's ledger."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from modfl.core.plugins import StrategySpec
from modfl.core.strategy import Phase, Strategy
from modfl.errors import UserError
from modfl.session import resolve_config, start_run


class _Typo(Strategy):
    def begin_round(self, r):
        return Phase("p", train=("encoderr",), upload=("encoderr",), download=self.ctx.modules)

    def end_phase(self, r, phase, result):
        return None


def test_unknown_module_is_refused_before_any_training_and_leaves_no_run_dir(tmp_path, monkeypatch):
    from modfl.core import plugins
    spec = StrategySpec(name="typo", description="names a module the model lacks", factory=_Typo)
    monkeypatch.setitem(plugins._cache, ("strategies", "typo"), spec)
    monkeypatch.setattr(plugins, "names", lambda kind, _n=plugins.names: _n(kind) + (["typo"] if kind == "strategies" else []))
    cfg = resolve_config({"strategy": "typo", "model": "toy", "rounds": 1, "clients": 2, "out": str(tmp_path)},
                         {"samples_per_client": 8}, None)
    with pytest.raises(UserError, match=r"unknown module\(s\) in train: encoderr; this model's modules are encoder"):
        start_run(cfg)
    assert list(tmp_path.iterdir()) == []          # nothing trained, evaluated or left behind


def test_cost_takes_plugin_options_and_equals_the_runs_ledger(modfl_bin, tmp_path):
    common = ["--model", "toy", "--clients", "3", "--rounds", "2"]
    c = subprocess.run([modfl_bin, "cost", *common, "--strategy", "static", "--modules", "4", "--json"],
                       capture_output=True, text=True, timeout=300)
    assert c.returncode == 0, c.stderr
    row = json.loads(c.stdout)[0]
    assert row["exact"]
    r = subprocess.run([modfl_bin, "train", *common, "--strategy", "static", "--modules", "4", "--eval-every", "0",
                        "--samples-per-client", "8", "--out", str(tmp_path), "--json"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    run_dir = Path(json.loads(r.stdout)["run_dir"])
    ledger = sum(int(x["bytes"]) for x in csv.DictReader((run_dir / "ledger.csv").open()))
    assert row["bytes_low"] == ledger
    # a plugin option with a non-default value reaches the estimate (FedLAMA's cohort size narrows the bound)
    full = json.loads(subprocess.run([modfl_bin, "cost", *common, "--strategy", "fedlama", "--json"],
                                     capture_output=True, text=True, timeout=300).stdout)[0]
    part = json.loads(subprocess.run([modfl_bin, "cost", *common, "--strategy", "fedlama", "--clients-per-round", "1",
                                      "--json"], capture_output=True, text=True, timeout=300).stdout)[0]
    assert part["bytes_high"] < full["bytes_high"]
    bad = subprocess.run([modfl_bin, "cost", *common, "--strategy", "a2", "--k", "2"], capture_output=True, text=True,
                         timeout=300)
    assert bad.returncode == 2 and "unknown option(s) --k" in bad.stderr and "Traceback" not in bad.stderr
