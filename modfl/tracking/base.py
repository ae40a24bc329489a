"""What every scalar logger shares (docs/tracking.md): the events turned into (step, {name: value}) writes, and the
exactly-once rule — a resumed run first writes what its store lacks of the history, then skips every (name, step) the
store already holds (a killed process may have logged a round after its last checkpoint; the resumed run recomputes
that round and must not log it twice)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path
from typing import Mapping

from modfl.core.observer import Observer, RunEnd, RunStart
from modfl.tracking import scalars as S


class ScalarLogger(Observer, ABC):
    """Subclasses implement `open(run) -> set of (name, step) already stored` and `write(batch)` (`{step: {name:
    value}}`, one call per flush), and may extend `run_end`, `run_aborted`, `close`.

    Points are buffered and written once per round, when its checkpoint is on disk (or at round end for a run without
    a run directory), and at the run's end or abort: one store transaction per round, not one per event, is what keeps
    MLflow's SQLite store within the overhead target (docs/BENCHMARKS.md, "Tracking")."""

    def __init__(self) -> None:
        self.seen: set[tuple[str, int]] = set()
        self.pending: dict[int, dict[str, float]] = {}
        self.modules: tuple[str, ...] = ()
        self.metric = ""
        self.run: RunStart | None = None

    # -- for subclasses -----------------------------------------------------------------------------------------------------
    @abstractmethod
    def open(self, run: RunStart) -> set[tuple[str, int]]:
        """Open the store; return the (name, step) pairs it already holds."""

    @abstractmethod
    def write(self, batch: Mapping[int, Mapping[str, float]]) -> None:
        """Write `{step: {name: value}}` to the store."""

    def flush(self) -> None:
        """Write what is buffered."""
        if self.pending:
            batch, self.pending = self.pending, {}
            self.write(batch)

    def first_eval(self, line: dict) -> None:
        """Called once, with the first evaluation line this process logs or replays (TensorBoard's hparams)."""

    # -- events ---------------------------------------------------------------------------------------------------------
    def run_start(self, run: RunStart) -> None:
        self.run = run
        self.modules, self.metric = tuple(run.modules), run.primary_metric
        self._first_eval_done = False
        self.seen = set(self.open(run))
        for step, values in S.history(run.history, run.ledger, self.modules, self.metric):
            self._emit(step, values)
        for ln in run.history:
            if ln.get("type") == "eval":
                self._note_eval(ln)
                break
        self.flush()

    def phase_end(self, line: dict, moved: Mapping[str, Mapping[str, int]]) -> None:
        self._emit(S.step_of(line["round"]), S.phase_scalars(line, moved, self.modules))

    def round_end(self, round: int, totals: dict) -> None:
        self._emit(S.step_of(round), S.round_scalars(totals))
        if self.run is not None and self.run.run_dir is None:
            self.flush()            # no checkpoint events to wait for

    def evaluated(self, line: dict) -> None:
        self._note_eval(line)
        self._emit(S.step_of(line["round"]), S.eval_scalars(line))
        self._emit(S.comm_step(line.get("bytes_cum", 0)), S.comm_scalars(line, self.metric))

    def checkpoint(self, round: int, path: Path) -> None:
        self.flush()

    def run_end(self, end: RunEnd) -> None:
        self.flush()

    def run_aborted(self, error: BaseException) -> None:
        self.flush()                # what was logged is right up to here; a resume completes it

    # -- the rule -----------------------------------------------------------------------------------------------------------
    def _note_eval(self, line: dict) -> None:
        if not self._first_eval_done:
            self._first_eval_done = True
            self.first_eval(line)

    def _emit(self, step: int, values: Mapping[str, float]) -> None:
        new = {k: v for k, v in values.items() if (k, step) not in self.seen}
        if new:
            self.pending.setdefault(step, {}).update(new)
            self.seen.update((k, step) for k in new)


def flat_config(config: Mapping, prefix: str = "") -> dict[str, object]:
    """`section.key` -> value (lists as comma-joined text): the config as hyper-parameters / params."""
    out: dict[str, object] = {}
    for k, v in config.items():
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flat_config(v, name + "."))
        elif isinstance(v, (list, tuple)):
            out[name] = ",".join(map(str, v))
        elif v is None:
            out[name] = "none"
        else:
            out[name] = v
    return out


def run_label(run: RunStart) -> str:
    """A run's name in a tracking UI: the suite's method/seed, else the run directory's name."""
    log = run.config.get("log") or {}
    if log.get("method"):
        return f"{log['method']}/seed{run.config['run']['seed']}"
    return run.run_dir.name if run.run_dir is not None else (run.config["run"].get("name") or "run")
