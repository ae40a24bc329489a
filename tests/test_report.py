"""modfl report on made-up run directories: known numbers in, known table, CSV and interpolation out."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import pytest

from modfl.errors import UserError
from modfl.reporting.report import build_report, to_csv, to_markdown, value_at
from modfl.reporting.runload import find_runs, load_run

GB = 10**9


def make_run(d: Path, *, strategy="fedavg", evals=(), phases=(), summary=True, compute_s=10.0, extra_cfg=""):
    """A run directory in the format modfl train writes. evals: (round, bytes, seen, similar, novel, overall)."""
    d.mkdir(parents=True)
    (d / "config.toml").write_text(f'[run]\nclients = 2\nseed = 0\n\n[strategy]\nname = "{strategy}"\n{extra_cfg}')
    lines = []
    for p in phases:
        lines.append({"type": "phase", "round": p[0], "phase_index": 0, "phase": p[1], "trained": p[2],
                      "uploaded": p[2], "similarity": p[3], "bytes_up": 0, "bytes_down": 0, "bytes_cum": p[4],
                      "loss": p[5], "wall_s": 1.0, "compute_s": 2.0})
    for r, b, se, si, no, ov in evals:
        lines.append({"type": "eval", "round": r, "bytes_cum": b, "seen/AP": se, "similar/AP": si,
                      "novel/AP": no, "overall/AP": ov, "overall/frames": 24.0})
    (d / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    if summary:
        total = max([e[1] for e in evals] + [0])
        (d / "summary.json").write_text(json.dumps({"strategy": "x", "bytes_total": total, "gb_total": total / GB,
                                                    "compute_s_mean": compute_s, "rounds_completed": 2,
                                                    "rounds_planned": 2, "stopped": None}))
    return d


@pytest.fixture
def suite_dir(tmp_path):
    """t1 ends at 0.2 GB, a2 at 0.15 GB, two seeds each; iso sends nothing."""
    s = tmp_path / "suite"
    make_run(s / "t1" / "seed0", evals=[(-1, 0, 0, 0, 0, 0), (0, GB // 10, 6, 4, 2, 10), (1, GB // 5, 30, 20, 10, 20)],
             compute_s=10.0)
    make_run(s / "t1" / "seed1", evals=[(-1, 0, 0, 0, 0, 0), (0, GB // 10, 8, 6, 4, 14), (1, GB // 5, 34, 24, 14, 24)],
             compute_s=12.0)
    sim = {"backbone": 0.5, "head": 0.9}
    make_run(s / "a2" / "seed0", strategy="adaptive", evals=[(-1, 0, 0, 0, 0, 0), (0, 15 * GB // 100, 20, 20, 14, 18)],
             phases=[(0, "full", ["backbone", "head"], sim, 10**8, 2.0), (0, "partial", ["head"], {}, 15 * 10**7, 1.5)])
    make_run(s / "a2" / "seed1", strategy="adaptive", evals=[(-1, 0, 0, 0, 0, 0), (0, 15 * GB // 100, 24, 22, 20, 22)],
             phases=[(0, "full", ["backbone", "head"], sim, 10**8, 2.0), (0, "partial", ["backbone"], {}, 15 * 10**7, 1.0)])
    make_run(s / "iso" / "seed0", strategy="iso", evals=[(-1, 0, 0, 0, 0, 0), (0, 0, 3, 3, 3, 3), (1, 0, 5, 5, 5, 5)])
    make_run(s / "iso" / "seed1", strategy="iso", evals=[(-1, 0, 0, 0, 0, 0), (0, 0, 4, 4, 4, 4), (1, 0, 7, 7, 7, 7)])
    return s


def test_interpolation_is_linear_in_bytes_and_holds_the_final_value(suite_dir):
    r = load_run(suite_dir / "t1" / "seed0")
    assert r.method == "t1" and r.seed == 0
    assert value_at(r, "overall/AP", 0) == 0
    assert value_at(r, "overall/AP", 0.05 * GB) == pytest.approx(5.0)
    assert value_at(r, "overall/AP", 0.15 * GB) == pytest.approx(15.0)
    assert value_at(r, "overall/AP", 0.2 * GB) == pytest.approx(20.0)
    assert value_at(r, "overall/AP", 0.9 * GB) == 20.0      # finished below the budget: its final model


def test_table_markdown_csv_and_default_budget(suite_dir):
    runs = find_runs([suite_dir])
    rep = build_report(runs, order=["iso", "t1", "a2"])
    assert rep.splits == ["seen", "similar", "novel", "overall"] and rep.metric == "AP"
    # iso sends nothing, so it does not lower the common budget: min(t1's 0.2, a2's 0.15)
    assert rep.budget_bytes == 0.15 * GB and rep.budget_is_default
    rows = {r.method: r for r in rep.rows}
    assert [r.method for r in rep.rows] == ["iso", "t1", "a2"]
    sd = math.sqrt(8)   # two seeds 4 apart: sample std sqrt(((-2)^2 + 2^2) / 1)
    assert rows["t1"].splits["seen"] == pytest.approx((32.0, sd))
    assert rows["t1"].splits["overall"] == pytest.approx((22.0, sd))
    assert rows["t1"].at_budget_values == pytest.approx([15.0, 19.0])
    assert rows["a2"].at_budget == pytest.approx((20.0, sd))
    assert rows["iso"].at_budget == pytest.approx((6.0, math.sqrt(2)))
    assert rows["t1"].compute_s == pytest.approx((11.0, math.sqrt(2)))
    md = to_markdown(rep)
    assert md.splitlines()[0] == ("| method | seeds | Seen AP | Similar AP | Novel AP | Overall AP | comm. GB | comp. s "
                                  "| overall AP @ 0.15 GB | overall AP last-3 mean | frontier |")
    assert ("| t1 | 2 | 32.00 ± 2.83 | 22.00 ± 2.83 | 12.00 ± 2.83 | 22.00 ± 2.83 | 0.2 | 11.0 ± 1.4 | 17.00 ± 2.83 "
            "| 17.00 ± 2.83 | yes |") in md
    assert ("| a2 | 2 | 22.00 ± 2.83 | 21.00 ± 1.41 | 17.00 ± 4.24 | 20.00 ± 2.83 | 0.15 | 10.0 ± 0.0 | 20.00 ± 2.83 "
            "| 20.00 ± 2.83 | yes |") in md
    assert ("| iso | 2 | 6.00 ± 1.41 | 6.00 ± 1.41 | 6.00 ± 1.41 | 6.00 ± 1.41 | 0 | 10.0 ± 0.0 | 6.00 ± 1.41 "
            "| 4.75 ± 1.06 | yes |") in md
    # each is cheapest at its level: iso sends nothing, a2 less than t1, t1 scores highest
    assert rep.frontier == ("iso", "a2", "t1")
    # a2 leads t1 by 3 AP at 0.15 GB; the stds add to 5.66, so the lead is within the spread
    assert "a2 leads with overall AP 20.00 ± 2.83 over 2 seed(s); runner-up t1 17.00 ± 2.83, gap 3.00" in rep.verdict
    assert "within the seed spread" in rep.verdict
    table = list(csv.DictReader(io.StringIO(to_csv(rep))))
    t1 = next(r for r in table if r["method"] == "t1")
    assert t1["seeds"] == "0 1" and float(t1["novel_AP_mean"]) == 12.0
    assert float(t1["overall_AP_std"]) == pytest.approx(sd)
    assert float(t1["gb_mean"]) == 0.2 and float(t1["budget_gb"]) == 0.15
    assert float(t1["overall_AP_at_budget_mean"]) == pytest.approx(17.0)


def test_explicit_budget_and_a_clear_win(suite_dir):
    rep = build_report(find_runs([suite_dir]), budget_gb=0.1)
    rows = {r.method: r for r in rep.rows}
    assert rows["t1"].at_budget_values == pytest.approx([10.0, 14.0])
    assert rows["a2"].at_budget_values == pytest.approx([18 * 0.1 / 0.15, 22 * 0.1 / 0.15])
    assert "a2 leads" in rep.verdict and "within the seed spread" in rep.verdict
    # past everyone's end: t1 holds 22 (mean of 20, 24) against a2's 20; with stds 2.83 each, still within
    rep = build_report(find_runs([suite_dir]), budget_gb=5)
    assert "t1 leads with overall AP 22.00 ± 2.83" in rep.verdict


def test_gap_larger_than_spread_and_single_seed(tmp_path):
    make_run(tmp_path / "t1" / "seed0", evals=[(-1, 0, 0, 0, 0, 0), (0, GB, 10, 10, 10, 10)])
    make_run(tmp_path / "t1" / "seed1", evals=[(-1, 0, 0, 0, 0, 0), (0, GB, 11, 11, 11, 11)])
    make_run(tmp_path / "a2" / "seed0", evals=[(-1, 0, 0, 0, 0, 0), (0, GB, 20, 20, 20, 20)])
    make_run(tmp_path / "a2" / "seed1", evals=[(-1, 0, 0, 0, 0, 0), (0, GB, 21, 21, 21, 21)])
    rep = build_report(find_runs([tmp_path]))
    assert rep.verdict.endswith("gap 10.00, larger than the seed spread (std 0.71 + 0.71)")
    rep = build_report(find_runs([tmp_path / "t1" / "seed0", tmp_path / "a2" / "seed0"]))
    assert "spread is unknown" in rep.verdict
    assert "| a2 | 1 | 20.00 |" in to_markdown(rep)


def test_unfinished_runs_torn_lines_staging_and_duplicates(tmp_path):
    d = make_run(tmp_path / "s" / "t1" / "seed0", evals=[(-1, 0, 0, 0, 0, 0), (0, GB, 4, 4, 4, 4)], summary=False)
    with open(d / "metrics.jsonl", "a") as f:
        f.write('{"type": "eval", "rou')            # killed mid-write: the torn last line is ignored
    r = load_run(d)
    assert not r.finished and len(r.evals) == 2 and r.bytes_total == 0
    rep = build_report(find_runs([tmp_path / "s"]))
    assert rep.rows[0].unfinished == 1 and "(1 unfinished)" in to_markdown(rep)
    (d / "metrics.jsonl").write_text('{"type": "eval", "rou\n{"type": "eval", "round": 0, "bytes_cum": 0}\n')
    with pytest.raises(UserError, match="line 1 is not JSON"):
        load_run(d)
    (d / "metrics.jsonl").write_text("")
    make_run(tmp_path / "s" / "t1" / ".staging-seed1" / "20260101-seed1", evals=[(-1, 0, 0, 0, 0, 0)])
    assert [x.path.name for x in find_runs([tmp_path / "s"])] == ["seed0"]
    make_run(tmp_path / "other" / "t1" / "seed0", evals=[(-1, 0, 0, 0, 0, 0)])
    with pytest.raises(UserError, match="seed 0 has 2 runs"):
        build_report(find_runs([tmp_path / "s", tmp_path / "other"]))
    with pytest.raises(UserError, match="no config.toml"):
        load_run(tmp_path)


def test_report_command_writes_files_and_plots(suite_dir, tmp_path):
    from modfl.experiments.cli import report
    (suite_dir / "suite.json").write_text(json.dumps({"methods": ["a2", "t1", "iso"]}))
    report(paths=[suite_dir], out_dir=None, budget_gb=None, metric=None, plots=True, as_json=False)
    rd = suite_dir / "report"
    assert (rd / "table.md").read_text().splitlines()[2].startswith("| a2 | 2 |")   # the suite's method order
    runs_csv = list(csv.DictReader(io.StringIO((rd / "runs.csv").read_text())))
    assert len(runs_csv) == 6 and {r["overall_AP_at_budget"] for r in runs_csv if r["method"] == "t1"} == {"15.0", "19.0"}
    assert sorted(p.name for p in (rd / "plots").iterdir()) == ["frontier.png", "loss.png", "metric_vs_comm.png",
                                                                 "selection.png", "similarity.png"]
    for p in (rd / "plots").iterdir():
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_pareto_front_keeps_only_the_undominated():
    from modfl.reporting.frontier import pareto_front
    pts = [("a", 0.1, 10.0), ("b", 0.2, 9.0), ("c", 0.2, 12.0), ("d", 0.05, 3.0), ("e", 0.1, 10.0),
           ("f", float("nan"), 30.0)]
    # b is beaten by c (same bytes, more AP) and by a; e ties a exactly (neither dominates); nan is left out
    assert pareto_front(pts) == ["d", "a", "e", "c"]
