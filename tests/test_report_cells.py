"""The last-3 mean and `modfl report` across cells, on made-up suite directories with known numbers."""

from __future__ import annotations

import csv
import io
import json
import math

import pytest

from modfl.errors import UserError
from modfl.reporting.cells import is_cells, load_cells, summarize, write_cells_report
from modfl.reporting.report import build_report, last_mean
from modfl.reporting.runload import find_runs, load_run
from test_report import GB, make_run


def _evals(final_values, step_bytes):
    """The untrained model, then one evaluation per value, each `step_bytes` further."""
    return [(-1, 0, 0, 0, 0, 0)] + [(i, (i + 1) * step_bytes, v, v, v, v) for i, v in enumerate(final_values)]


def test_last_mean_averages_the_last_three_trained_evaluations(tmp_path):
    r = load_run(make_run(tmp_path / "t1" / "seed0", evals=_evals([1, 10, 20, 30, 41], GB // 10)))
    assert last_mean(r, "overall/AP") == pytest.approx(91 / 3)          # 20, 30, 41
    assert last_mean(r, "overall/AP", n=1) == 41
    short = load_run(make_run(tmp_path / "t1" / "seed1", evals=_evals([4, 8], GB // 10)))
    assert last_mean(short, "overall/AP") == pytest.approx(6.0)         # fewer than three: what there is
    untrained = load_run(make_run(tmp_path / "t1" / "seed2", evals=[(-1, 0, 5, 5, 5, 5)]))
    assert math.isnan(last_mean(untrained, "overall/AP"))               # round -1 is not a trained model
    rows = {x.method: x for x in build_report(find_runs([tmp_path])).rows}
    assert rows["t1"].last_values[:2] == pytest.approx([91 / 3, 6.0])


def _cell(root, name, t1, a2, *, a2_bytes=GB // 20):
    """A suite directory: t1 and a2, two seeds; t1 moves GB/10 per evaluation, a2 `a2_bytes`."""
    d = root / name
    for seed, (tv, av) in enumerate(zip(t1, a2)):
        make_run(d / "t1" / f"seed{seed}", evals=_evals(tv, GB // 10))
        make_run(d / "a2" / f"seed{seed}", strategy="adaptive", evals=_evals(av, a2_bytes))
    (d / "suite.json").write_text(json.dumps({"name": name, "methods": ["t1", "a2"], "seeds": [0, 1]}))
    return d


@pytest.fixture
def cells(tmp_path):
    # cell A: t1 last-3 means 20 and 22, a2 10 and 12 -> a2 at 0.5 of t1 at equal compute, beyond the spread
    a = _cell(tmp_path, "iid", t1=[[0, 19, 20, 21], [0, 21, 22, 23]], a2=[[0, 9, 10, 11], [0, 11, 12, 13]])
    # cell B: a2 ends level with t1 (last-3 means 20/22 against 20/22) and leads at equal communication
    b = _cell(tmp_path, "objects", t1=[[0, 19, 20, 21], [0, 21, 22, 23]], a2=[[0, 19, 20, 21], [0, 21, 22, 23]])
    return [a, b]


def test_summary_fractions_and_verdicts_at_equal_compute_and_communication(cells):
    assert is_cells(cells) and not is_cells(cells[:1])
    loaded = load_cells(cells)
    rows = {(r.cell, r.method): r for r in summarize(loaded)}
    sd = math.sqrt(2)
    iid_a2, obj_a2, iid_t1 = rows[("iid", "a2")], rows[("objects", "a2")], rows[("iid", "t1")]
    assert iid_t1.last == pytest.approx((21.0, sd)) and iid_t1.frac_compute[0] == pytest.approx(1.0)
    assert iid_t1.verdict_compute == iid_t1.verdict_comm == "reference"
    assert iid_a2.last == pytest.approx((11.0, sd)) and iid_a2.final == pytest.approx((12.0, sd))
    assert iid_a2.frac_compute == pytest.approx((11 / 21, sd / 21))
    assert iid_a2.verdict_compute == "loses to"                          # gap 10 > 2 sqrt(2)
    assert obj_a2.frac_compute[0] == pytest.approx(1.0) and obj_a2.verdict_compute == "matches"
    # the common budget is a2's end, 0.2 GB (4 evaluations x 0.05); t1 is at its second evaluation there (0.2 GB)
    assert loaded[1].report.budget_bytes == 0.2 * GB
    assert rows[("objects", "t1")].at_budget == pytest.approx((20.0, sd))
    assert obj_a2.at_budget == pytest.approx((22.0, sd)) and obj_a2.frac_comm[0] == pytest.approx(22 / 20)
    assert obj_a2.verdict_comm == "matches"                              # gap 2 < 2 sqrt(2)
    assert iid_a2.at_budget == pytest.approx((12.0, sd)) and iid_a2.verdict_comm == "loses to"


def test_write_cells_report_tables_summary_csv_and_figure(cells, tmp_path):
    out = tmp_path / "report"
    rows, written = write_cells_report(load_cells(cells), out)
    assert (out / "iid" / "table.md").is_file() and (out / "objects" / "runs.csv").is_file()
    md = (out / "cells.md").read_text()
    assert "| iid | a2 | 2 | 12.00 ± 1.41 | 11.00 ± 1.41 | 0.524 ± 0.067 | loses to |" in md
    table = list(csv.DictReader(io.StringIO((out / "cells.csv").read_text())))
    assert [(r["cell"], r["method"]) for r in table] == [("iid", "t1"), ("iid", "a2"), ("objects", "t1"),
                                                          ("objects", "a2")]
    assert float(table[3]["frac_comm_mean"]) == pytest.approx(1.1)
    assert (out / "plots" / "cells.png").read_bytes()[:4] == b"\x89PNG" and out / "plots" / "cells.png" in written


@pytest.mark.slow
def test_the_cli_reports_across_cells_and_refuses_a_cell_without_the_reference(cells, tmp_path):
    import subprocess
    import sys
    r = subprocess.run([sys.executable, "-m", "modfl.cli", "report", *map(str, cells), "--out", str(tmp_path / "rep"),
                        "--no-plots", "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)
    assert data["cells"] == ["iid", "objects"] and data["reference"] == "t1" and len(data["rows"]) == 4
    assert (tmp_path / "rep" / "cells.md").is_file() and (tmp_path / "rep" / "iid" / "table.md").is_file()
    r = subprocess.run([sys.executable, "-m", "modfl.cli", "report", *map(str, cells), "--out", str(tmp_path / "rep"),
                        "--no-plots", "--reference", "t9"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "no t9 runs" in r.stderr and "Traceback" not in r.stderr
    with pytest.raises(UserError, match="no t9 runs"):
        summarize(load_cells(cells), reference="t9")
