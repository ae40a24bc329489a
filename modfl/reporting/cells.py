"""`modfl report` across cells: several suite output directories (one per regime cell), one Table I per cell, and a
summary of every method against a reference method (t1) in each cell.

A cell is a suite output directory (it holds `suite.json`); `modfl report CELL_DIR CELL_DIR ...` with two or more of
them reports across cells. Per cell and method the summary gives:

- **at equal local compute**: the headline metric's last-3 mean (`report.last_mean`, mean ± std over seeds) and its
  fraction of the reference's (the ratio of the means; ± the std over seeds of value / reference mean). The suites
  give every method the same local compute (t1 at 2R rounds, the two-phase methods at R), so the end of each run is
  the equal-compute point; the last-3 mean is used because one run's successive evaluations differ by several AP.
  The final evaluation alone is in the table too.
- **at equal communication**: the headline metric interpolated at the cell's budget (the largest every communicating
  method reached, or `--budget-gb`), exactly as in the cell's own table, and its fraction of the reference's there.
- **a verdict** against the reference at each: "beats" / "loses to" when the gap exceeds the summed seed stds,
  "matches" when it is within them, "?" when a side has one seed (no spread).

`plot_cells` draws those fractions by cell (one bar per method, the reference at 1), the picture that answers "in
which regime does a module-wise method beat t1?".
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from modfl.errors import UserError
from modfl.reporting.report import GB, Report, build_report, fmt_ms, group_by_method, last_mean, mean_std, \
    per_run_csv, to_csv, to_markdown, value_at
from modfl.reporting.runload import RunRecord, find_runs

REFERENCE = "t1"


@dataclass
class Cell:
    name: str
    path: Path
    runs: list[RunRecord]
    order: list[str] | None
    report: Report


@dataclass
class CellRow:
    cell: str
    method: str
    seeds: int
    final: tuple[float, float | None]
    last: tuple[float, float | None]
    frac_compute: tuple[float, float | None]
    at_budget: tuple[float, float | None] | None
    frac_comm: tuple[float, float | None] | None
    verdict_compute: str
    verdict_comm: str


def is_cells(paths: Sequence[Path]) -> bool:
    """Two or more suite output directories: report across cells."""
    return len(paths) > 1 and all((Path(p) / "suite.json").is_file() for p in paths)


def load_cells(paths: Sequence[Path], *, budget_gb: float | None = None, metric: str | None = None) -> list[Cell]:
    cells: list[Cell] = []
    for p in paths:
        p = Path(p)
        info = json.loads((p / "suite.json").read_text())
        name = str(info.get("name") or p.name)
        if any(c.name == name for c in cells):
            name = p.name
        if any(c.name == name for c in cells):
            raise UserError(f"{p}: two cells are both called {name!r}; give each cell its own suite output directory")
        runs = find_runs([p])
        order = info.get("methods")
        cells.append(Cell(name, p, runs, order, build_report(runs, budget_gb=budget_gb, metric=metric, order=order)))
    return cells


def _verdict(m: float, s: float | None, ref_m: float, ref_s: float | None) -> str:
    if m != m or ref_m != ref_m:
        return "-"
    if s is None or ref_s is None:
        return "?"
    gap = m - ref_m
    if abs(gap) <= s + ref_s:
        return "matches"
    return "beats" if gap > 0 else "loses to"


def _fraction(values: list[float], ref_mean: float) -> tuple[float, float | None]:
    vals = [v for v in values if v == v]
    if not vals or not ref_mean or ref_mean != ref_mean:
        return math.nan, None
    return mean_std([v / ref_mean for v in vals])


def summarize(cells: Sequence[Cell], reference: str = REFERENCE) -> list[CellRow]:
    """One row per (cell, method): see the module docstring."""
    out: list[CellRow] = []
    for cell in cells:
        rep = cell.report
        okey = f"{rep.headline_split}/{rep.metric}"
        groups = group_by_method(cell.runs, cell.order)
        if reference not in groups:
            raise UserError(f"{cell.path}: no {reference} runs, so nothing to compare the methods with; "
                            f"run the cell's {reference} or pick another --reference")
        ref_last = mean_std([v for v in (last_mean(r, okey) for r in groups[reference]) if v == v])
        ref_comm = None
        if rep.budget_bytes is not None:
            ref_comm = mean_std([v for v in (value_at(r, okey, rep.budget_bytes) for r in groups[reference]) if v == v])
        for method, rs in groups.items():
            lasts = [last_mean(r, okey) for r in rs]
            last = mean_std([v for v in lasts if v == v])
            row = next(x for x in rep.rows if x.method == method)
            at, frac_comm, v_comm = None, None, "-"
            if ref_comm is not None and row.at_budget_values is not None:
                at = row.at_budget
                frac_comm = _fraction(row.at_budget_values, ref_comm[0])
                v_comm = _verdict(*at, *ref_comm)
            v_compute = _verdict(*last, *ref_last)
            if method == reference:
                v_compute = v_comm = "reference"
            out.append(CellRow(cell.name, method, len(rs), row.splits[rep.headline_split], last,
                               _fraction(lasts, ref_last[0]), at, frac_comm, v_compute, v_comm))
    return out


def _budget_text(cells: Sequence[Cell]) -> str:
    return "; ".join(f"{c.name} {c.report.budget_bytes / GB:.4g} GB" for c in cells if c.report.budget_bytes is not None)


def summary_markdown(cells: Sequence[Cell], rows: Sequence[CellRow], reference: str = REFERENCE) -> str:
    rep = cells[0].report
    what = f"{rep.headline_split} {rep.metric}"
    h = ["cell", "method", "seeds", f"final {what}", f"last-3 mean {what}", f"/ {reference} (equal compute)",
         f"vs {reference}", f"{what} @ budget", f"/ {reference} (equal comm.)", f"vs {reference} "]
    lines = ["| " + " | ".join(h) + " |", "|" + "|".join("---" for _ in h) + "|"]
    for r in rows:
        cells_ = [r.cell, r.method, str(r.seeds), fmt_ms(*r.final), fmt_ms(*r.last), fmt_ms(*r.frac_compute, ".3f"),
                  r.verdict_compute, fmt_ms(*r.at_budget) if r.at_budget else "-",
                  fmt_ms(*r.frac_comm, ".3f") if r.frac_comm else "-", r.verdict_comm]
        lines.append("| " + " | ".join(cells_) + " |")
    note = (f"\nEqual compute: each run's last-3 mean (the mean of its last three evaluations), mean ± std over seeds; "
            f"the fraction is of {reference}'s mean (± the std over seeds). Equal communication: interpolated at each "
            f"cell's budget ({_budget_text(cells)}). \"beats\" / \"loses to\": the gap to {reference} exceeds the "
            f"summed seed stds; \"matches\": within them; \"?\": one seed, no spread.\n")
    return "\n".join(lines) + "\n" + note


def summary_csv(rows: Sequence[CellRow]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["cell", "method", "seeds", "final_mean", "final_std", "last3_mean", "last3_std", "frac_compute_mean",
                "frac_compute_std", "verdict_compute", "at_budget_mean", "at_budget_std", "frac_comm_mean",
                "frac_comm_std", "verdict_comm"])

    def num(x):
        return "" if x is None or x != x else repr(float(x))

    for r in rows:
        at = r.at_budget or (None, None)
        fc = r.frac_comm or (None, None)
        w.writerow([r.cell, r.method, r.seeds, num(r.final[0]), num(r.final[1]), num(r.last[0]), num(r.last[1]),
                    num(r.frac_compute[0]), num(r.frac_compute[1]), r.verdict_compute, num(at[0]), num(at[1]),
                    num(fc[0]), num(fc[1]), r.verdict_comm])
    return buf.getvalue()


def plot_cells(rows: Sequence[CellRow], path: Path, reference: str = REFERENCE) -> Path:
    """Two panels, each method's fraction of the reference by cell: at equal compute and at equal communication."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    cells = list(dict.fromkeys(r.cell for r in rows))
    methods = [m for m in dict.fromkeys(r.method for r in rows) if m != reference]
    cmap = plt.get_cmap("tab10")
    fig, axes = plt.subplots(1, 2, figsize=(max(8.0, 1.6 * len(cells) + 3), 4.2), sharey=True)
    width = 0.8 / max(1, len(methods))
    for ax, attr, title in ((axes[0], "frac_compute", "equal local compute (last-3 mean)"),
                            (axes[1], "frac_comm", "equal communication")):
        for j, m in enumerate(methods):
            vals = [next((getattr(r, attr) for r in rows if r.cell == c and r.method == m), None) for c in cells]
            ys = [v[0] if v else np.nan for v in vals]
            es = [(v[1] or 0.0) if v else 0.0 for v in vals]
            xs = np.arange(len(cells)) + (j - (len(methods) - 1) / 2) * width
            ax.bar(xs, ys, width, yerr=es, capsize=2, color=cmap(j % 10), label=m)
        ax.axhline(1.0, color="black", linewidth=1, linestyle="--", label=f"{reference} = 1")
        ax.set_xticks(np.arange(len(cells)), cells, rotation=20, ha="right", fontsize=8)
        ax.set_title(title, fontsize=10)
    axes[0].set_ylabel(f"fraction of {reference}'s value")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_cells_report(cells: Sequence[Cell], out_dir: Path, *, plots: bool = True,
                       reference: str = REFERENCE) -> tuple[list[CellRow], list[Path]]:
    """OUT/<cell>/{table.md,table.csv,runs.csv,plots/} per cell, then OUT/cells.md, cells.csv and plots/cells.png."""
    from modfl.core.rundir import atomic_write_text

    rows = summarize(cells, reference)
    written: list[Path] = []
    for c in cells:
        d = Path(out_dir) / c.name
        d.mkdir(parents=True, exist_ok=True)
        atomic_write_text(d / "table.md", to_markdown(c.report))
        atomic_write_text(d / "table.csv", to_csv(c.report))
        atomic_write_text(d / "runs.csv", per_run_csv(c.runs, c.report))
        if plots:
            from modfl.reporting.report_plots import write_report_plots
            written += write_report_plots(group_by_method(c.runs, c.order), c.report, d / "plots")
    atomic_write_text(Path(out_dir) / "cells.md", summary_markdown(cells, rows, reference))
    atomic_write_text(Path(out_dir) / "cells.csv", summary_csv(rows))
    if plots:
        written.append(plot_cells(rows, Path(out_dir) / "plots" / "cells.png", reference))
    return rows, written
