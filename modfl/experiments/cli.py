"""`modfl experiment SUITE.toml` and `modfl report RUN_DIR... | SUITE_DIR` (docs/experiments.md).

Two single commands (positional arguments cannot sit on a typer group), mounted by `modfl.cli`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from modfl.core.plugins import CommandSpec
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from modfl.errors import UserError

out = Console()
err = Console(stderr=True)


def _plan_table(suite, statuses, out_dir: Path) -> Table:
    """The suite's plan: one row per (method, seed) with its strategy, rounds and state."""
    t = Table(title=f"suite {suite.name}: {len(suite.methods)} methods x {len(suite.seeds)} seeds -> {out_dir}")
    for c in ("method", "seed", "strategy", "rounds", "state", "detail"):
        t.add_column(c)
    for st in statuses:
        r = st.run
        params = " ".join(f"{k}={v}" for k, v in r.config["strategy"].items() if k != "name")
        t.add_row(escape(r.method), str(r.seed), escape(f"{r.config['strategy']['name']} {params}".strip()),
                  str(r.config["run"].get("rounds", "default")), st.state, escape(st.detail))
    return t


def _execute_with_progress(suite, statuses, jobs: int, threads: Optional[int]):
    """Train what is not done, with a progress bar; Ctrl-C / SIGTERM leave a suite the same command continues."""
    from modfl.experiments.runner import execute, fmt_duration
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("rounds"),
                  TimeElapsedColumn(), TextColumn("{task.fields[eta]}"), console=err, transient=False) as bar:
        total = sum(int(st.run.config["run"].get("rounds") or 0) for st in statuses)
        task = bar.add_task(f"suite {suite.name}", total=total, eta="")

        def update(info: dict) -> None:
            bar.update(task, completed=info["done_rounds"],
                       description=f"suite {suite.name}: {info['runs_done']}/{info['runs_total']} runs"
                                   + (f", {info['failed']} failed" if info["failed"] else ""),
                       eta=f"ETA {fmt_duration(info['eta_s'])}  " + escape(", ".join(info["running"])))

        try:
            outcomes = execute(statuses, jobs=jobs, threads=threads, on_update=update)
        except KeyboardInterrupt as e:
            from modfl.core.interrupts import Terminated
            term = isinstance(e, Terminated)        # SIGTERM: 143, as `modfl train` exits (modfl.core.interrupts)
            err.print(f"{'terminated' if term else 'interrupted'}; rerun the same command to continue the suite "
                      "(finished runs are kept, the others resume from their last round)")
            raise typer.Exit(143 if term else 130)
    return outcomes


def experiment(
    suite_file: Path = typer.Argument(..., help="suite TOML (suites/cpu.toml, suites/paper.toml, or your own)"),
    out_dir: Optional[Path] = typer.Option(None, "--out", help="suite output directory (default runs/suite-<name>)"),
    only: Optional[list[str]] = typer.Option(None, "--only", help="run only these methods (repeatable, or comma-separated)"),
    seeds: Optional[str] = typer.Option(None, "--seeds", help="run only these of the suite's seeds, e.g. 0,1"),
    sets: Optional[list[str]] = typer.Option(None, "--set", help="override every run's config: SECTION.KEY=VALUE "
                                             "(TOML value; repeatable), e.g. --set run.rounds=1"),
    dry_run: bool = typer.Option(False, "--dry-run", help="show the plan and each run's state; train nothing"),
    jobs: int = typer.Option(1, "--jobs", min=1, help="runs trained at the same time (each gets cores / jobs threads)"),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, help="torch threads per run (default cores / jobs)"),
) -> None:
    """Train every (method, seed) of a suite, one `modfl train` process per run; finished runs are skipped, crashed
    ones resumed. Rerun the same command to continue an interrupted suite."""
    from modfl.experiments.runner import classify, run_threads, train_command, validate_configs, write_suite_files
    from modfl.experiments.suite import load_suite

    suite = load_suite(suite_file)
    out_dir = out_dir or Path("runs") / f"suite-{suite.name}"
    only_list = [o.strip() for item in only or [] for o in item.split(",") if o.strip()]
    try:
        seed_list = [int(x) for x in seeds.split(",") if x.strip()] if seeds else None
    except ValueError:
        raise UserError(f"--seeds {seeds!r}: give integers separated by commas, e.g. --seeds 0,1") from None
    runs = suite.plan(out_dir, only_list or None, list(sets) if sets else None, seed_list)
    validate_configs(runs, suite)          # before anything is written: a refused suite leaves no folder
    write_suite_files(suite, out_dir, runs)
    statuses = [classify(r) for r in runs]
    out.print(_plan_table(suite, statuses, out_dir))
    bad = [st for st in statuses if st.state == "mismatch"]
    if bad:
        raise UserError(bad[0].detail)
    if dry_run:
        for st in statuses:
            if st.state != "done":
                out.print(escape(" ".join(train_command(st, run_threads(threads, jobs)))), highlight=False,
                          soft_wrap=True)
        return
    outcomes = _execute_with_progress(suite, statuses, jobs, threads)
    failed = [o for o in outcomes if o.state == "failed"]
    ran = [o for o in outcomes if o.state == "finished"]
    out.print(f"{len(ran)} trained, {sum(o.state == 'done' for o in outcomes)} already done, {len(failed)} failed; "
              f"report: modfl report {out_dir}")
    for o in failed:
        err.print(f"[red]failed[/] {escape(o.run.method)} seed {o.run.seed} (exit {o.rc}); log {escape(str(o.log))}; "
                  "rerun the same command to resume it", highlight=False)
    if failed:
        raise typer.Exit(1)


def report(
    paths: list[Path] = typer.Argument(..., help="run directories, or a suite output directory"),
    out_dir: Optional[Path] = typer.Option(None, "--out", help="where table.md/csv and plots go "
                                           "(default <SUITE_DIR>/report, or ./report for several paths)"),
    budget_gb: Optional[float] = typer.Option(None, "--budget-gb", help="compare methods at this communication "
                                              "(default: the largest budget every communicating method reached)"),
    metric: Optional[str] = typer.Option(None, "--metric", help="metric to report (default: the task's headline metric)"),
    plots: bool = typer.Option(True, "--plots/--no-plots", help="write the PNG plots"),
    as_json: bool = typer.Option(False, "--json", help="print the report as JSON on stdout"),
    reference: str = typer.Option("t1", "--reference", help="across cells: the method the others are a fraction of"),
) -> None:
    """Table I over seeds (mean ± std), communication GB, computation seconds, and the winner at equal
    communication; writes table.md, table.csv, runs.csv and plots/. Two or more suite directories (cells): one
    table per cell plus a summary against --reference (cells.md, cells.csv, plots/cells.png)."""
    from modfl.core.rundir import atomic_write_text
    from modfl.reporting.cells import is_cells
    from modfl.reporting.report import build_report, group_by_method, headers, per_run_csv, table_cells, to_csv, \
        to_markdown
    from modfl.reporting.runload import find_runs

    if is_cells(paths):
        return _report_cells(paths, out_dir, budget_gb, metric, plots, as_json, reference)
    runs = find_runs(list(paths))
    order = None
    if len(paths) == 1 and (paths[0] / "suite.json").is_file():
        order = json.loads((paths[0] / "suite.json").read_text()).get("methods")
    rep = build_report(runs, budget_gb=budget_gb, metric=metric, order=order)
    if out_dir is None:
        out_dir = paths[0] / "report" if len(paths) == 1 and not (paths[0] / "config.toml").exists() \
            else Path("report")
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "table.md", to_markdown(rep))
    atomic_write_text(out_dir / "table.csv", to_csv(rep))
    atomic_write_text(out_dir / "runs.csv", per_run_csv(runs, rep))
    written = []
    if plots:
        from modfl.reporting.report_plots import write_report_plots
        written = write_report_plots(group_by_method(runs, order), rep, out_dir / "plots")
    if as_json:
        return _report_json(rep)
    t = Table(title=f"{len(runs)} runs, {rep.metric} (mean ± std over seeds)")
    for i, h in enumerate(headers(rep)):
        t.add_column(escape(h), justify="left" if i == 0 else "right")
    for cells in table_cells(rep):
        t.add_row(*[escape(c) for c in cells])
    out.print(t)
    out.print(escape(rep.verdict[0].upper() + rep.verdict[1:]) + ".", highlight=False)
    out.print(f"wrote {escape(str(out_dir))}/table.md, table.csv, runs.csv"
              + (f" and {len(written)} plots in plots/" if written else ""), highlight=False)


def _report_json(rep) -> None:
    """`modfl report --json`: the report on stdout."""
    import sys
    sys.stdout.write(json.dumps({
        "metric": rep.metric, "splits": rep.splits, "headline_split": rep.headline_split, "budget_gb": None if rep.budget_bytes is None
        else rep.budget_bytes / 1e9, "verdict": rep.verdict,
        "rows": [{"method": r.method, "seeds": r.seeds, "unfinished": r.unfinished,
                  "splits": {s: {"mean": m, "std": sd} for s, (m, sd) in r.splits.items()},
                  "gb": {"mean": r.gb[0], "std": r.gb[1]},
                  "compute_s": {"mean": r.compute_s[0], "std": r.compute_s[1]},
                  "at_budget": None if r.at_budget is None else {"mean": r.at_budget[0], "std": r.at_budget[1],
                                                                 "values": r.at_budget_values},
                  "last3": None if r.last is None else {"mean": r.last[0], "std": r.last[1],
                                                        "values": r.last_values}}
                 for r in rep.rows]}) + "\n")


def _report_cells(paths: list[Path], out_dir: Optional[Path], budget_gb: Optional[float], metric: Optional[str],
                  plots: bool, as_json: bool, reference: str) -> None:
    """`modfl report CELL_DIR CELL_DIR ...` (modfl.reporting.cells): a table per cell and the cross-cell summary."""
    import dataclasses
    import sys

    from modfl.reporting.cells import load_cells, write_cells_report
    from modfl.reporting.report import fmt_ms
    cells = load_cells(paths, budget_gb=budget_gb, metric=metric)
    out_dir = out_dir or Path("report")
    rows, written = write_cells_report(cells, out_dir, plots=plots, reference=reference)
    if as_json:
        sys.stdout.write(json.dumps({"reference": reference, "cells": [c.name for c in cells],
                                     "verdicts": {c.name: c.report.verdict for c in cells},
                                     "rows": [dataclasses.asdict(r) for r in rows]}) + "\n")
        return
    rep = cells[0].report
    t = Table(title=f"{len(cells)} cells, {rep.headline_split} {rep.metric} against {reference} (mean ± std over seeds)")
    for h in ("cell", "method", "seeds", "last-3 mean", f"/ {reference} (compute)", "", "@ budget",
              f"/ {reference} (comm.)", " "):
        t.add_column(escape(h))
    for r in rows:
        t.add_row(*[escape(x) for x in (
            r.cell, r.method, str(r.seeds), fmt_ms(*r.last), fmt_ms(*r.frac_compute, ".3f"), r.verdict_compute,
            fmt_ms(*r.at_budget) if r.at_budget else "-", fmt_ms(*r.frac_comm, ".3f") if r.frac_comm else "-",
            r.verdict_comm)])
    out.print(t)
    out.print(f"wrote {escape(str(out_dir))}/cells.md, cells.csv and one table per cell in {escape(str(out_dir))}/<cell>/"
              + (f"; {len(written)} plots" if written else ""), highlight=False)


EXPERIMENT = CommandSpec(name="experiment", description="Run a suite of methods x seeds, resumable (docs/experiments.md)",
                         command=experiment)
REPORT = CommandSpec(name="report", description="Table I, the task's metric at equal communication and plots of runs "
                     "or a suite", command=report)
