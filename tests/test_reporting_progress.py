"""What `modfl train` prints: one compact line per round and a split x metric summary table (full detail in --json)."""

import json
import os
import re
import subprocess

import pytest
from rich.console import Console

from modfl.reporting.progress import RunDisplay, summary_table


def _gpd_eval(r, scale):
    line = {"type": "eval", "round": r, "bytes_cum": 0}
    for s, frames in (("seen", 8.0), ("similar", 8.0), ("novel", 8.0), ("overall", 24.0)):
        line.update({f"{s}/AP": 1.5 * scale, f"{s}/AP_0.8": 2.0 * scale, f"{s}/AP_0.4": 0.5 * scale,
                     f"{s}/frames": frames})
    return line


@pytest.mark.slow
def test_toy_run_prints_one_line_per_round_and_a_split_table(modfl_bin, tmp_path):
    # a narrow terminal: rich must not wrap a round's line into several
    env = dict(os.environ, COLUMNS="80")
    r = subprocess.run([modfl_bin, "train", "--model", "toy", "--rounds", "2", "--strategy", "adaptive", "--zeta", "1",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    rounds = [ln for ln in lines if re.match(r"round \d+  ", ln)]
    assert [ln.split()[1] for ln in rounds] == ["0", "1"]
    metrics = [json.loads(x) for x in next(tmp_path.iterdir()).joinpath("metrics.jsonl").read_text().splitlines()]
    for r_, ln in enumerate(rounds):
        phases = [m for m in metrics if m["type"] == "phase" and m["round"] == r_]
        ev = next(m for m in metrics if m["type"] == "eval" and m["round"] == r_)
        assert f"loss {phases[0]['loss']:.4g} {phases[1]['loss']:.4g}" in ln
        assert re.search(r"\d (kB|MB) \(Σ [\d.]+ (kB|MB)\)", ln)
        assert "S_m " + " ".join(f"{v:.2f}" for v in phases[0]["similarity"].values()) in ln
        assert f"full[all] partial[{','.join(phases[1]['uploaded'])}]" in ln       # the selected module
        assert ln.endswith(f"accuracy test {ev['test/accuracy']:.4g}")             # the primary metric per split
    assert any(ln.startswith("before training  accuracy test ") for ln in lines)
    assert not any("test/accuracy=" in ln for ln in lines)                          # no dump of every sub-metric
    header = next(ln for ln in lines if "split" in ln)
    assert re.findall(r"\w+", header) == ["split", "accuracy", "mse"]
    row = next(ln for ln in lines if re.match(r"\W*test\W", ln))
    assert row.count("→") == 2                                                      # before training → final


def test_summary_table_is_split_by_metric_with_before_and_final():
    t = summary_table(_gpd_eval(11, 2.0), _gpd_eval(-1, 0.0))
    assert [c.header for c in t.columns] == ["split", "AP", "AP_0.8", "AP_0.4", "frames"]
    assert list(t.columns[0].cells) == ["seen", "similar", "novel", "overall"]
    assert list(t.columns[1].cells) == ["0 → 3"] * 4
    assert list(t.columns[4].cells) == ["8", "8", "8", "24"]                        # unchanged: shown once
    assert summary_table(None) is None


def test_round_line_of_a_gpd_run():
    console = Console(width=60, record=True)
    d = RunDisplay(console)
    sim = {"backbone": 0.1, "graspable": 0.5, "view": 0.9, "crop": 0.3, "grasp_head": 0.7}
    d.phase_end({"round": 3, "phase": "full", "loss": 2.5, "bytes_up": 4_000_000, "bytes_down": 0,
                     "bytes_cum": 9_000_000, "similarity": sim, "trained": list(sim), "uploaded": list(sim)})
    d.phase_end({"round": 3, "phase": "partial", "loss": 2.25, "bytes_up": 1_000_000, "bytes_down": 5_000_000,
                     "bytes_cum": 15_000_000, "similarity": {}, "trained": ["view", "crop"], "uploaded": ["view", "crop"]})
    d.evaluated(_gpd_eval(3, 1.0))
    out = console.export_text().splitlines()
    assert out == ["S_m below is per module in partition order: backbone graspable view crop grasp_head",
                   "round 3  loss 2.5 2.25  10 MB (Σ 15 MB)  S_m 0.10 0.50 0.90 0.30 0.70  full[all] "
                   "partial[view,crop]  AP seen 1.5 similar 1.5 novel 1.5 overall 1.5"]
