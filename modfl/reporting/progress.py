"""What `modfl train` shows while it runs: a progress bar, one line per round, and a split × metric summary.

The line of a round holds what a user watches for: the loss of each phase, the bytes the round moved (and the run's
total so far), the module-wise similarity S_m (in partition order; a legend names the modules once), the modules each
phase exchanged, and the task's primary metric per split when the round was evaluated. Every sub-metric, per phase and
per split, stays in `metrics.jsonl`, `summary.json` and `--json`; the screen shows only what fits on one line.
"""

from __future__ import annotations

from typing import Any, Iterable, Mapping

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from modfl.core.observer import Observer, RunStart

_NOT_METRICS = ("type", "round", "bytes_cum")


def fmt_bytes(n: float) -> str:
    """Decimal units, as the ledger's GB (10^9 bytes): 0 B, 940 kB, 1.18 MB, 2.5 GB."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{int(n)} B"


def fmt_value(v: float) -> str:
    """Counts as integers, everything else with four significant digits (percentages, rates, losses)."""
    if isinstance(v, float) and v.is_integer() and abs(v) >= 1:
        return str(int(v))
    return f"{v:.4g}"


def split_metrics(line: dict | None) -> dict[str, dict[str, float]]:
    """An eval line's flat `split/metric` keys as {split: {metric: value}}, in the order the task reported them."""
    out: dict[str, dict[str, float]] = {}
    for key, v in (line or {}).items():
        if key in _NOT_METRICS or "/" not in key or not isinstance(v, (int, float)):
            continue
        split, metric = key.rsplit("/", 1)
        out.setdefault(split, {})[metric] = float(v)
    return out


class RunDisplay(Observer):
    """The CLI's observer of the federation loop (modfl.core.observer): a progress bar while the run lasts (from
    run_start to close), one line per round.

    `metric` is the task's primary metric (`Task.primary_metric`), the one shown per split on each round's line; until
    it is set, the first metric each split reports is shown (every built-in task reports its primary metric first).
    `modules` are the partition's module names; a phase that exchanges all of them shows as "all". Until they are
    set, the modules seen so far in the run's phases stand for them.
    """

    def __init__(self, console: Console, quiet: bool = False, metric: str | None = None,
                 modules: Iterable[str] | None = None):
        self.console = console
        self.quiet = quiet
        self.metric = metric
        self.modules = tuple(modules) if modules is not None else None
        self._seen_modules: set[str] = set()
        self.progress: Progress | None = None
        self._rounds = self._clients = None
        self._pending: list[dict] = []  # phase lines of the round whose line is not printed yet
        self._legend_shown = False

    # -- events ---------------------------------------------------------------------------------------------------------
    name = "display"

    def run_start(self, run: RunStart) -> None:
        self.metric = run.primary_metric or self.metric
        self.modules = tuple(run.modules) or self.modules
        if self.quiet or self.progress is not None:
            return
        self.progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TimeElapsedColumn(), console=self.console, transient=False)
        self.progress.start()
        self._rounds = self.progress.add_task("rounds", total=run.rounds, completed=run.start_round)
        self._clients = self.progress.add_task("clients", total=run.clients)

    def close(self) -> None:
        self._flush()  # the last round when it was not evaluated (e.g. a budget stop)
        if self.progress is not None:
            self.progress.stop()
            self.progress = None

    def phase_start(self, r, pi, phase, n):
        if self._pending and self._pending[0]["round"] != r:
            self._flush()  # the previous round had no evaluation: its line is complete now
        if self.progress:
            mods = ",".join(phase.train) if len(phase.train) < 6 else f"{len(phase.train)} modules"
            self.progress.reset(self._clients, total=n)
            self.progress.update(self._clients, description=f"round {r} phase {phase.name} [{mods}]")
            self.progress.update(self._rounds, completed=r)

    def client_done(self, cid):
        if self.progress:
            self.progress.advance(self._clients)

    def phase_end(self, line, moved: Mapping[str, Mapping[str, int]] | None = None):
        self._pending.append(line)
        self._seen_modules.update(line.get("trained") or (), line.get("uploaded") or (), line.get("similarity") or ())

    def evaluated(self, line):
        r = line["round"]
        if r < 0:
            self._print(f"before training  {self._metric_text(line)}")
        elif self._pending and self._pending[0]["round"] == r:
            self._flush(line)
        else:  # evaluated without phases shown here (a resumed run that had nothing left to train)
            self._flush()
            self._print(f"{self._round_label(r)}  {self._metric_text(line)}")
        if self.progress:
            self.progress.update(self._rounds, completed=r + 1)

    # -- the line of a round -------------------------------------------------------------------------------------------
    def _flush(self, eval_line: dict | None = None) -> None:
        if not self._pending:
            return
        phases, self._pending = self._pending, []
        self._print(self.round_line(phases, eval_line))

    @staticmethod
    def _round_label(r: int) -> str:
        return f"round {r}"  # 0-based, as in metrics.jsonl and the checkpoints

    def round_line(self, phases: list[dict], eval_line: dict | None = None) -> str:
        """One line: loss per phase, bytes (round and run total), S_m, modules exchanged per phase, metric per split."""
        parts = [self._round_label(phases[0]["round"])]
        losses = [fmt_value(p["loss"]) if p.get("loss") is not None else "-" for p in phases]
        parts.append("loss " + " ".join(losses))
        moved = sum(p["bytes_up"] + p["bytes_down"] for p in phases)
        parts.append(f"{fmt_bytes(moved)} (Σ {fmt_bytes(phases[-1].get('bytes_cum', moved))})")
        sim = next((p["similarity"] for p in phases if p.get("similarity")), None)
        if sim:
            if not self._legend_shown:
                self._print("S_m below is per module in partition order: " + " ".join(sim))
                self._legend_shown = True
            # None: the module's aggregate update is zero, so S_m is undefined
            parts.append("S_m " + " ".join("undef" if v is None else f"{v:.2f}" for v in sim.values()))
        parts.append(" ".join(f"{p['phase']}[{self._modules_text(p)}]" for p in phases))
        if eval_line is not None:
            parts.append(self._metric_text(eval_line))
        return "  ".join(parts)

    def _modules_text(self, phase: dict) -> str:
        # what the phase exchanged (uploaded and aggregated): the selection a module-wise strategy made
        up = phase.get("uploaded") or []
        if not up:
            return "none"
        if set(up) == set(self.modules if self.modules is not None else self._seen_modules):
            return "all"
        return ",".join(up)

    def _metric_text(self, line: dict) -> str:
        per_split = split_metrics(line)
        if not per_split:
            return ""
        name = self.metric or next((m for m in next(iter(per_split.values())) if not m.endswith("_std")), None)
        vals = [f"{s} {fmt_value(m[name])}" for s, m in per_split.items() if name in m]
        return f"{name} " + " ".join(vals) if vals else ""

    def _print(self, text: str) -> None:
        if self.quiet:
            return
        console = self.progress.console if self.progress else self.console
        # soft_wrap: a narrow terminal wraps the line itself; rich must not cut it into several lines
        console.print(escape(text), highlight=False, soft_wrap=True)

    # -- the final summary ---------------------------------------------------------------------------------------------
    def summary(self, s: dict) -> None:
        final, initial = s.get("final_eval"), s.get("initial_eval")
        self._line(f"run summary: {s['strategy']} on {s['model']} ({s['preset']})")
        table = summary_table(final, initial)
        if table is not None:
            self.console.print(table)
            notes = []
            if split_metrics(initial):
                notes.append(f"before training → after round {final['round']}")
            if any(m.endswith("_std") for vals in split_metrics(final).values() for m in vals):
                notes.append("mean over the clients' models (their std in summary.json)")
            if notes:
                self._line("; ".join(notes))
        facts = [
            f"{s['rounds_completed']}/{s['rounds_planned']} rounds, {s['clients']} clients",
            f"communication {s['gb_total']:.6f} GB (up {s['bytes_up']:,} B, down {s['bytes_down']:,} B)",
            f"compute per client mean {s['compute_s_mean']:.2f} s, max {s['compute_s_max']:.2f} s",
            f"wall {s['wall_s']:.1f} s",
        ]
        self._line("; ".join(facts))
        codec = codec_line(s.get("codec"))
        if codec:
            self._line(codec)
        if s.get("stopped"):
            self._line(f"stopped: {s['stopped']}")
        self._line(f"run directory: {s['run_dir']}")

    def _line(self, text: str) -> None:
        self.console.print(escape(text), highlight=False, soft_wrap=True)


def codec_line(codec: dict | None) -> str:
    """What the run's codecs were and which modules they carried losslessly ("" for a run without codecs)."""
    if not codec or (codec.get("up") == "none" and codec.get("down") == "none" and not codec.get("policy")):
        return ""
    up = codec.get("policy") or codec.get("up")
    parts = [f"codecs: up {up}, down {codec.get('down')}"]
    for d in ("up", "down"):
        lossless = codec.get(f"lossless_{d}") or []
        if lossless and codec.get(d) != "none":
            parts.append(f"lossless {d} for {', '.join(lossless)}")
    return "; ".join(parts)


def summary_table(final: dict | None, initial: dict | None = None) -> Table | None:
    """Rows: the splits in the order the task reported them (an aggregate entry it adds, last); columns: their metrics.

    A cell reads "before training → final" when the run has an initial evaluation and the value changed, else one
    value (a frame count does not change). Clients' spread (`*_std`, strategies that evaluate each client's model)
    stays in summary.json.
    """
    after = split_metrics(final)
    if not after:
        return None
    before = split_metrics(initial)
    metrics: list[str] = []
    for m in _flatten(after.values()):
        if not m.endswith("_std") and m not in metrics:
            metrics.append(m)
    t = Table()
    t.add_column("split")
    for m in metrics:
        t.add_column(m, justify="right")
    for split, vals in after.items():
        row = [split]
        for m in metrics:
            v, b = vals.get(m), before.get(split, {}).get(m)
            if v is None:
                row.append("")
            elif b is None or b == v:
                row.append(fmt_value(v))
            else:
                row.append(f"{fmt_value(b)} → {fmt_value(v)}")
        t.add_row(*row)
    return t


def _flatten(dicts: Iterable[dict[str, Any]]) -> list[str]:
    return [k for d in dicts for k in d]
