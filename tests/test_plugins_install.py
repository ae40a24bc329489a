"""The example plugin distributions in plugins/: installed, discovered through entry points, listed by `modfl plugins`,
and trained end to end with `modfl train` - third-party code that modfl itself never names."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from urllib.parse import unquote, urlparse

import pytest

ROOT = Path(__file__).resolve().parents[1]
PIP = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]

PLUGINS = {
    "normselect": ("modfl-normselect", {("modfl.strategies", "normselect", "modfl_normselect:PLUGIN")}),
    "visuomotor": ("modfl-visuomotor", {("modfl.models", "visuomotor", "modfl_visuomotor.model:PLUGIN"),
                                        ("modfl.tasks", "reach", "modfl_visuomotor.task:PLUGIN")}),
}


def _installed_from(dist: str) -> Path | None:
    try:
        d = metadata.distribution(dist)
    except metadata.PackageNotFoundError:
        return None
    info = json.loads(d.read_text("direct_url.json") or "{}")
    if not info.get("dir_info", {}).get("editable"):
        return None
    return Path(unquote(urlparse(info["url"]).path)).resolve()


@pytest.fixture(scope="module")
def installed():
    """Every plugins/<name> installed editable from this checkout; installs what bin/bootstrap has not (and removes
    only what it installed itself)."""
    added = []
    for folder, (dist, _) in PLUGINS.items():
        if _installed_from(dist) != ROOT / "plugins" / folder:
            # --no-build-isolation: build with the venv's setuptools, nothing is downloaded
            subprocess.run(PIP + ["install", "--no-deps", "--no-build-isolation", "-e", str(ROOT / "plugins" / folder)],
                           check=True, capture_output=True, text=True)
            added.append(dist)
    import importlib
    importlib.invalidate_caches()
    yield
    for dist in added:
        subprocess.run(PIP + ["uninstall", "-y", dist], capture_output=True, text=True)


def modfl(*args, env=None, timeout=300):
    e = {k: v for k, v in os.environ.items() if k != "MODFL_DISABLE_PLUGIN_AUTOLOAD"}
    e.update(env or {})
    e.setdefault("COLUMNS", "200")
    return subprocess.run([sys.executable, "-m", "modfl.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=e, cwd=ROOT)


@pytest.mark.parametrize("folder", sorted(PLUGINS))
def test_installed_editable_from_this_checkout_with_its_entry_points(installed, folder):
    dist, eps = PLUGINS[folder]
    assert _installed_from(dist) == ROOT / "plugins" / folder
    got = {(ep.group, ep.name, ep.value) for ep in metadata.distribution(dist).entry_points}
    assert got == eps
    discovered = {(ep.group, ep.name) for group in {g for g, _, _ in eps} for ep in metadata.entry_points(group=group)
                  if ep.dist is not None and ep.dist.name == dist}
    assert discovered == {(g, n) for g, n, _ in eps}


@pytest.mark.slow
def test_modfl_plugins_lists_them_and_the_switch_hides_them(installed):
    r = modfl("plugins", "--json")
    assert r.returncode == 0, r.stderr
    rows = {(x["group"], x["name"]): x for x in json.loads(r.stdout)}
    for group, name, dist in [("strategies", "normselect", "modfl-normselect"),
                              ("models", "visuomotor", "modfl-visuomotor"), ("tasks", "reach", "modfl-visuomotor")]:
        row = rows[(group, name)]
        assert row["distribution"] == dist and row["version"] == "0.1.0" and row["error"] is None
        assert "example plugin" in row["description"]
    assert rows[("strategies", "adaptive")]["distribution"] == "modfl"
    off = modfl("plugins", "--json", env={"MODFL_DISABLE_PLUGIN_AUTOLOAD": "1"})
    assert off.returncode == 0, off.stderr
    names = {(x["group"], x["name"]) for x in json.loads(off.stdout)}
    assert ("strategies", "normselect") not in names and ("models", "visuomotor") not in names
    assert ("strategies", "adaptive") in names
    table = modfl("models", "visuomotor", "--json")
    assert table.returncode == 0, table.stderr
    assert [m["module"] for m in json.loads(table.stdout)["modules"]] == \
        ["vision", "proprio", "fusion", "motion_head", "gripper_head"]


TINY_REACH = ["--clients", "3", "--rounds", "2", "--samples-per-client", "16", "--test-samples", "32",
              "--episodes", "4", "--horizon", "4", "--eval-every", "0"]


def _train(tmp_path, *args):
    r = modfl("train", *args, "--out", str(tmp_path), "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads(r.stdout)
    run_dir = Path(summary["run_dir"])
    lines = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return summary, run_dir, lines


def _ledger_total(run_dir: Path) -> int:
    rows = (run_dir / "ledger.csv").read_text().splitlines()[1:]
    return sum(int(r.rsplit(",", 1)[1]) for r in rows)


@pytest.mark.slow
def test_train_third_party_strategy_on_third_party_model(installed, tmp_path):
    summary, run_dir, lines = _train(tmp_path, "--strategy", "normselect", "--zeta", "2", "--score", "relative",
                                     "--model", "visuomotor", *TINY_REACH)
    assert summary["strategy"] == "n2" and summary["model"] == "visuomotor" and summary["rounds_completed"] == 2
    assert 0.0 <= summary["final_eval"]["test/success"] <= 1.0 and "test/action_mse" in summary["final_eval"]
    phases = [ln for ln in lines if ln["type"] == "phase"]
    assert [p["phase"] for p in phases] == ["full", "partial"] * 2
    assert all(len(p["uploaded"]) == 2 for p in phases if p["phase"] == "partial")
    assert _ledger_total(run_dir) == summary["bytes_total"]
    cfg = (run_dir / "config.toml").read_text()
    assert 'name = "normselect"' in cfg and 'name = "reach"' in cfg
    est = modfl("cost", "--model", "visuomotor", "--clients", "3", "--rounds", "2", "--strategy", "normselect",
                "--json")
    assert est.returncode == 0, est.stderr
    (row,) = json.loads(est.stdout)
    assert row["bytes_low"] <= summary["bytes_total"] <= row["bytes_high"]


@pytest.mark.slow
@pytest.mark.parametrize("strategy", [("adaptive", "--zeta", "2"), ("static", "--modules", "45")])
def test_module_wise_builtins_train_the_plugin_model_unchanged(installed, tmp_path, strategy):
    summary, run_dir, lines = _train(tmp_path, "--strategy", *strategy, "--model", "visuomotor", *TINY_REACH)
    assert summary["rounds_completed"] == 2 and summary["model"] == "visuomotor"
    partial = [ln for ln in lines if ln["type"] == "phase" and ln["phase"] == "partial"]
    assert len(partial) == 2 and all(len(p["uploaded"]) == 2 for p in partial)
    if strategy[0] == "static":
        assert summary["strategy"] == "m45"
        assert all(p["uploaded"] == ["motion_head", "gripper_head"] for p in partial)
    else:
        assert summary["strategy"] == "a2" and all(set(p["similarity"]) == {
            "vision", "proprio", "fusion", "motion_head", "gripper_head"} for p in lines
            if p["type"] == "phase" and p["phase"] == "full")
    assert _ledger_total(run_dir) == summary["bytes_total"]


REACH_SUITE = """
name = "reach"
seeds = [0]
methods = ["t1", "a2"]
[run]
clients = 2
rounds = 1
eval_every = 1
[model]
name = "visuomotor"
preset = "tiny"
[task]
samples_per_client = 8
test_samples = 16
episodes = 2
horizon = 2
"""


@pytest.mark.slow
def test_a_visuomotor_suite_is_reported_in_its_tasks_words(installed, tmp_path):
    """`modfl experiment` then `modfl report` on the plugin's task: its metric (success) and split (test) head the
    table, the CSVs and the JSON; no grasp word appears (issue 23: the task owns its vocabulary)."""
    suite, out = tmp_path / "reach.toml", tmp_path / "out"
    suite.write_text(REACH_SUITE)
    ran = modfl("experiment", str(suite), "--out", str(out), timeout=900)
    assert ran.returncode == 0, ran.stdout[-2000:] + ran.stderr[-2000:]
    for m in ("t1", "a2"):
        summary = json.loads((out / m / "seed0" / "summary.json").read_text())
        assert summary["vocabulary"] == {"splits": ["test"], "metric": "success", "summary_split": None}
    rep = modfl("report", str(out), "--json")
    assert rep.returncode == 0, rep.stderr
    data = json.loads(rep.stdout)
    assert data["metric"] == "success" and data["splits"] == ["test"] and data["headline_split"] == "test"
    assert [r["method"] for r in data["rows"]] == ["t1", "a2"] and list(data["rows"][0]["splits"]) == ["test"]
    shown = modfl("report", str(out), "--no-plots")
    assert shown.returncode == 0, shown.stderr
    assert "Test success" in shown.stdout and "test success @" in shown.stdout
    files = {name: (out / "report" / name).read_text() for name in ("table.md", "table.csv", "runs.csv")}
    head = files["table.md"].splitlines()[0]
    assert head.startswith("| method | seeds | Test success | comm. GB | comp. s | test success @ "), head
    assert files["table.csv"].splitlines()[0].split(",")[3:5] == ["test_success_mean", "test_success_std"]
    assert "test_success_at_budget" in files["runs.csv"].splitlines()[0]
    for text in (shown.stdout, rep.stdout, *files.values()):
        assert "AP" not in text and "overall" not in text.lower()
