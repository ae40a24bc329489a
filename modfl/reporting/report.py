"""`modfl report`: the paper's Table I over seeds, and every method's metric at one common communication budget.

Table I layout: one row per method; per evaluation split the final metric as mean ± std over seeds (sample standard
deviation, n - 1; one seed has no spread), the communication in GB (10^9 bytes, from the ledger's total) and the
computation cost (cumulative local-training seconds per client, mean over clients, then over seeds). The splits, their
order, the metric and the split that ranks methods (the headline split) are the task's (`modfl.core.vocabulary`,
read from the runs by `runload.runs_vocabulary`); `--metric` picks another of the task's metrics.

Equal communication: a run's metric is a function of the bytes it has moved, known at its evaluations (each eval line
carries `bytes_cum`). Between two evaluations it is interpolated linearly in cumulative bytes; past its last
evaluation a run holds its final model, so a run that finished below the budget scores its final value there. The
default budget is the largest one every communicating method reached: the minimum over those runs of their last
evaluation's bytes (methods that send nothing, like iso, do not lower it). The winner is the method with the highest
mean of the headline split's metric at the budget; its lead is "within the spread" when the ±1 std intervals of the winner and the runner-up overlap
(gap < std_winner + std_runner_up).

Last-3 mean: beside each run's final value, the mean of its last LAST_N evaluations of the trained model (fewer when
it has fewer), a less noisy end point: one run's successive evaluations of a few dozen test frames differ by several
AP. A suite that evaluates at matching local compute (t1 every 2k rounds, the two-phase methods every k) makes those
evaluations match across methods. The Table I columns and the equal-communication verdict use the final value and
the interpolated curve as before; the cross-cell summary (`modfl.reporting.cells`) ranks on the last-3 mean.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from typing import Sequence

from modfl.errors import UserError
from modfl.reporting.frontier import report_front
from modfl.reporting.runload import RunRecord, runs_vocabulary

GB = 1e9
LAST_N = 3          # evaluations averaged by the "last-3 mean"


def mean_std(xs: Sequence[float]) -> tuple[float, float | None]:
    xs = [float(x) for x in xs]
    if not xs:
        return math.nan, None
    m = sum(xs) / len(xs)
    if len(xs) < 2:
        return m, None
    return m, math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1))


def fmt_ms(m: float, s: float | None, spec: str = ".2f") -> str:
    """`mean ± std`; the mean alone when there is no spread (one seed)."""
    if m != m:
        return "-"
    return f"{m:{spec}}" if s is None else f"{m:{spec}} ± {s:{spec}}"


def _fmt_gb(m: float, s: float | None) -> str:
    # every seed of a method moves the same bytes unless a budget or an adaptive choice differs: show a spread only then
    return fmt_ms(m, s if s else None, ".4g")


def group_by_method(runs: Sequence[RunRecord], order: Sequence[str] | None = None) -> dict[str, list[RunRecord]]:
    groups: dict[str, list[RunRecord]] = {}
    for m in order or ():
        groups[m] = []
    for r in runs:
        groups.setdefault(r.method, []).append(r)
    for m in groups:
        groups[m].sort(key=lambda r: r.seed)
        seeds = [r.seed for r in groups[m]]
        if len(set(seeds)) != len(seeds):
            dup = sorted({s for s in seeds if seeds.count(s) > 1})
            paths = [str(r.path) for r in groups[m] if r.seed == dup[0]]
            raise UserError(f"method {m!r} seed {dup[0]} has {len(paths)} runs ({paths[0]}, {paths[1]}"
                            f"{', ...' if len(paths) > 2 else ''}); pass one run directory per (method, seed)")
    return {m: rs for m, rs in groups.items() if rs}


def curve(run: RunRecord, key: str) -> list[tuple[int, float]]:
    """(bytes_cum, value) of the run's evaluations in order of bytes; at equal bytes the later evaluation wins."""
    pts: dict[int, tuple[int, float]] = {}
    for e in run.evals:
        if key in e.values:
            prev = pts.get(e.bytes_cum)
            if prev is None or e.round >= prev[0]:
                pts[e.bytes_cum] = (e.round, e.values[key])
    return [(b, v) for b, (_, v) in sorted(pts.items())]


def value_at(run: RunRecord, key: str, budget_bytes: float) -> float:
    """The run's `key` at `budget_bytes` cumulative bytes (module docstring: linear between evaluations)."""
    pts = curve(run, key)
    if not pts:
        return math.nan
    if budget_bytes < pts[0][0]:
        return math.nan          # no evaluation that early (e.g. eval_every = 0 skips the untrained model)
    for (b0, v0), (b1, v1) in zip(pts, pts[1:]):
        if b0 <= budget_bytes <= b1:
            return v0 + (v1 - v0) * (budget_bytes - b0) / (b1 - b0)
    return pts[-1][1]


@dataclass
class MethodRow:
    method: str
    seeds: list[int]
    splits: dict[str, tuple[float, float | None]]   # split -> (mean, std) of the final value
    gb: tuple[float, float | None]
    compute_s: tuple[float, float | None]
    unfinished: int
    at_budget: tuple[float, float | None] | None = None
    at_budget_values: list[float] | None = None
    last: tuple[float, float | None] | None = None        # the headline split's last-3 mean, mean ± std over seeds
    last_values: list[float] | None = None


def _final(run: RunRecord, key: str) -> float:
    last = [e for e in run.evals if key in e.values]
    if not last:
        return math.nan
    return max(last, key=lambda e: (e.round, e.bytes_cum)).values[key]


def last_mean(run: RunRecord, key: str, n: int = LAST_N) -> float:
    """The mean of `key` over the run's last `n` evaluations of a trained model (round >= 0); NaN when there is none."""
    pts = sorted((e.round, e.bytes_cum, e.values[key]) for e in run.evals if key in e.values and e.round >= 0)
    if not pts:
        return math.nan
    tail = pts[-n:]
    return sum(v for _, _, v in tail) / len(tail)


def default_budget(groups: dict[str, list[RunRecord]], key: str) -> float | None:
    """Bytes: the largest budget every communicating method reached (module docstring)."""
    reached = [max(b for b, _ in curve(r, key)) for rs in groups.values() for r in rs
               if curve(r, key) and r.bytes_total > 0]
    return min(reached) if reached else None


@dataclass
class Report:
    metric: str
    splits: list[str]
    headline_split: str         # the split whose metric ranks methods (the budget column, the verdict, the plot)
    rows: list[MethodRow]
    budget_bytes: float | None
    budget_is_default: bool
    verdict: str
    frontier: tuple[str, ...] = ()      # methods no other beats on both GB and the final headline metric


def build_report(runs: Sequence[RunRecord], *, budget_gb: float | None = None, metric: str | None = None,
                 order: Sequence[str] | None = None) -> Report:
    if not runs:
        raise UserError("no runs to report on")
    groups = group_by_method(runs, order)
    vocab = runs_vocabulary(list(runs))
    splits, metric = runs[0].splits_and_metric(metric, vocab)
    for r in runs[1:]:
        s2, _ = r.splits_and_metric(metric, vocab)
        for s in s2:
            if s not in splits:
                splits.append(s)
    if not splits:
        raise UserError(f"no evaluation with metric {metric!r} in {runs[0].path}/metrics.jsonl; "
                        "run with --eval-every >= 0 so the run is evaluated, or name the metric with --metric")
    if vocab is not None:
        splits = vocab.order(splits)
    headline = (vocab.headline_split(splits) if vocab is not None else None) or splits[-1]
    okey = f"{headline}/{metric}"
    if budget_gb is not None:
        if budget_gb < 0:
            raise UserError(f"--budget-gb must be >= 0, not {budget_gb}")
        budget, is_default = budget_gb * GB, False
    else:
        budget, is_default = default_budget(groups, okey), True
    rows = []
    for m, rs in groups.items():
        row = MethodRow(
            method=m, seeds=[r.seed for r in rs],
            splits={s: mean_std([v for v in (_final(r, f"{s}/{metric}") for r in rs) if v == v]) for s in splits},
            gb=mean_std([r.bytes_total / GB for r in rs]),
            compute_s=mean_std([r.compute_s_mean for r in rs]),
            unfinished=sum(not r.finished for r in rs))
        row.last_values = [last_mean(r, okey) for r in rs]
        row.last = mean_std([v for v in row.last_values if v == v])
        if budget is not None:
            vals = [value_at(r, okey, budget) for r in rs]
            row.at_budget_values = vals
            row.at_budget = mean_std([v for v in vals if v == v])
        rows.append(row)
    verdict = _verdict(rows, budget, is_default, headline, metric)
    rep = Report(metric, splits, headline, rows, budget, is_default, verdict)
    rep.frontier = tuple(report_front(rep))
    return rep


def _verdict(rows: list[MethodRow], budget: float | None, is_default: bool, headline: str, metric: str) -> str:
    if budget is None:
        return "no communicating method was evaluated, so there is no common budget"
    ranked = sorted((r for r in rows if r.at_budget and r.at_budget[0] == r.at_budget[0]),
                    key=lambda r: -r.at_budget[0])
    where = (f"{budget / GB:.4g} GB (the largest budget every communicating method reached)" if is_default
             else f"{budget / GB:.4g} GB")
    if not ranked:
        return f"at {where}: no method has an evaluation to interpolate"
    w = ranked[0]
    wm, ws = w.at_budget
    lead = f"at {where}, {w.method} leads with {headline} {metric} {fmt_ms(wm, ws)} over {len(w.seeds)} seed(s)"
    if len(ranked) == 1:
        return lead
    r2 = ranked[1]
    rm, rs = r2.at_budget
    gap = wm - rm
    text = f"{lead}; runner-up {r2.method} {fmt_ms(rm, rs)}, gap {gap:.2f}"
    if ws is None or rs is None:
        return text + "; a method has one seed, so the spread is unknown and the gap cannot be judged"
    if gap < ws + rs:
        return text + f", within the seed spread (std {ws:.2f} + {rs:.2f}): not a clear win"
    return text + f", larger than the seed spread (std {ws:.2f} + {rs:.2f})"


# -- output -----------------------------------------------------------------------------------------------------------
def headers(rep: Report) -> list[str]:
    h = ["method", "seeds"] + [f"{s.capitalize()} {rep.metric}" for s in rep.splits] + ["comm. GB", "comp. s"]
    if rep.budget_bytes is not None:
        h.append(f"{rep.headline_split} {rep.metric} @ {rep.budget_bytes / GB:.4g} GB")
    h.append(f"{rep.headline_split} {rep.metric} last-{LAST_N} mean")
    return h + ["frontier"]


def table_cells(rep: Report) -> list[list[str]]:
    out = []
    for r in rep.rows:
        seeds = str(len(r.seeds)) + (f" ({r.unfinished} unfinished)" if r.unfinished else "")
        cells = [r.method, seeds] + [fmt_ms(*r.splits[s]) for s in rep.splits]
        cells += [_fmt_gb(*r.gb), fmt_ms(*r.compute_s, ".1f")]
        if rep.budget_bytes is not None:
            cells.append(fmt_ms(*r.at_budget) if r.at_budget else "-")
        cells.append(fmt_ms(*r.last) if r.last else "-")
        out.append(cells + ["yes" if r.method in rep.frontier else ""])
    return out


def to_markdown(rep: Report) -> str:
    h = headers(rep)
    lines = ["| " + " | ".join(h) + " |", "|" + "|".join("---" for _ in h) + "|"]
    lines += ["| " + " | ".join(c) + " |" for c in table_cells(rep)]
    return "\n".join(lines) + "\n\n" + rep.verdict[0].upper() + rep.verdict[1:] + ".\n"


def _num(x: float | None) -> str:
    return "" if x is None or x != x else repr(float(x))


def to_csv(rep: Report) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    cols = ["method", "seeds", "unfinished"]
    for s in rep.splits:
        cols += [f"{s}_{rep.metric}_mean", f"{s}_{rep.metric}_std"]
    cols += ["gb_mean", "gb_std", "compute_s_mean", "compute_s_std", "budget_gb",
             f"{rep.headline_split}_{rep.metric}_at_budget_mean", f"{rep.headline_split}_{rep.metric}_at_budget_std",
             f"{rep.headline_split}_{rep.metric}_last{LAST_N}_mean", f"{rep.headline_split}_{rep.metric}_last{LAST_N}_std",
             "frontier"]
    w.writerow(cols)
    for r in rep.rows:
        row = [r.method, " ".join(str(s) for s in r.seeds), r.unfinished]
        for s in rep.splits:
            row += [_num(r.splits[s][0]), _num(r.splits[s][1])]
        row += [_num(r.gb[0]), _num(r.gb[1]), _num(r.compute_s[0]), _num(r.compute_s[1]),
                _num(None if rep.budget_bytes is None else rep.budget_bytes / GB)]
        row += [_num(r.at_budget[0]), _num(r.at_budget[1])] if r.at_budget else ["", ""]
        row += [_num(r.last[0]), _num(r.last[1])] if r.last else ["", ""]
        w.writerow(row + [int(r.method in rep.frontier)])
    return buf.getvalue()


def per_run_csv(runs: Sequence[RunRecord], rep: Report) -> str:
    """One row per run: the numbers the table aggregates, so any cell can be checked by hand."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["method", "seed", "finished", "run_dir"] + [f"{s}_{rep.metric}" for s in rep.splits]
               + ["gb", "compute_s_mean", f"{rep.headline_split}_{rep.metric}_at_budget",
                  f"{rep.headline_split}_{rep.metric}_last{LAST_N}"])
    okey = f"{rep.headline_split}/{rep.metric}"
    for r in sorted(runs, key=lambda r: (r.method, r.seed)):
        w.writerow([r.method, r.seed, int(r.finished), str(r.path)]
                   + [_num(_final(r, f"{s}/{rep.metric}")) for s in rep.splits]
                   + [_num(r.bytes_total / GB), _num(r.compute_s_mean),
                      _num(None if rep.budget_bytes is None else value_at(r, okey, rep.budget_bytes)),
                      _num(last_mean(r, okey))])
    return buf.getvalue()
