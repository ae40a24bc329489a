"""Rich progress display for `modfl train`: round, phase, client; and the final summary table."""

from __future__ import annotations

from contextlib import contextmanager

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from modfl.core.federation import Hooks


class RunDisplay:
    def __init__(self, console: Console, quiet: bool = False):
        self.console = console
        self.quiet = quiet
        self.progress: Progress | None = None
        self._rounds = self._clients = None

    def hooks(self) -> Hooks:
        return Hooks(phase_start=self._phase_start, client_done=self._client_done, phase_end=self._phase_end,
                     evaluated=self._evaluated)

    @contextmanager
    def live(self, total_rounds: int, start_round: int, clients: int):
        if self.quiet:
            yield
            return
        self.progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TimeElapsedColumn(), console=self.console, transient=False)
        with self.progress:
            self._rounds = self.progress.add_task("rounds", total=total_rounds, completed=start_round)
            self._clients = self.progress.add_task("clients", total=clients)
            yield
        self.progress = None

    def _phase_start(self, r, pi, phase, n):
        if self.progress:
            mods = ",".join(phase.train) if len(phase.train) < 6 else f"{len(phase.train)} modules"
            self.progress.reset(self._clients, total=n)
            self.progress.update(self._clients, description=f"round {r} phase {phase.name} [{mods}]")
            self.progress.update(self._rounds, completed=r)

    def _client_done(self, cid):
        if self.progress:
            self.progress.advance(self._clients)

    def _phase_end(self, line):
        if self.progress:
            sim = line.get("similarity") or {}
            # None: the module's aggregate update is zero, so S_m is undefined
            simtxt = " ".join(f"{k}={'undef' if v is None else format(v, '.3f')}" for k, v in sim.items())
            loss = line.get("loss")
            self.progress.console.print(
                f"round {line['round']} {line['phase']:<8} loss {loss if loss is None else round(loss, 4)}  "
                f"up {line['bytes_up'] / 1e6:.3f} MB down {line['bytes_down'] / 1e6:.3f} MB  {simtxt}",
                highlight=False)

    def _evaluated(self, line):
        if self.progress:
            vals = " ".join(f"{k}={v:.4f}" for k, v in line.items() if k not in ("type", "round", "bytes_cum")
                            and isinstance(v, float))
            when = "before training" if line["round"] < 0 else f"round {line['round']}"
            self.progress.console.print(f"{when} eval   {vals}", highlight=False)
            self.progress.update(self._rounds, completed=line["round"] + 1)

    def summary(self, s: dict) -> None:
        t = Table(title=f"run summary: {s['strategy']} on {s['model']} ({s['preset']})")
        init = s.get("initial_eval") or {}
        t.add_column("quantity")
        t.add_column("value", justify="right")
        if init:
            t.add_column("before training", justify="right")
        pad = [""] if init else []
        t.add_row("rounds", f"{s['rounds_completed']} / {s['rounds_planned']}", *pad)
        t.add_row("clients", str(s["clients"]), *pad)
        t.add_row("communication (GB)", f"{s['gb_total']:.6f}", *pad)
        t.add_row("bytes up / down", f"{s['bytes_up']:,} / {s['bytes_down']:,}", *pad)
        t.add_row("compute per client, mean / max (s)", f"{s['compute_s_mean']:.2f} / {s['compute_s_max']:.2f}", *pad)
        t.add_row("wall time (s)", f"{s['wall_s']:.1f}", *pad)
        for k, v in (s.get("final_eval") or {}).items():
            if k not in ("type", "round", "bytes_cum") and isinstance(v, float):
                before = init.get(k)
                t.add_row(k, f"{v:.4f}", *([f"{before:.4f}"] if isinstance(before, float) else pad))
        if s.get("stopped"):
            t.add_row("stopped", s["stopped"], *pad)
        t.add_row("run directory", s["run_dir"], *pad)
        self.console.print(t)
