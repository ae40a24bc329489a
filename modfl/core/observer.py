"""Observers of a run: everything that watches a federation without steering it (docs/architecture.md, "Observers").

The CLI's progress display, the plot writer, the TensorBoard and MLflow loggers and any third-party observer (entry-point
group `modfl.observers`, docs/plugins.md "Observers") listen to the same events, in this order:

    run_start(RunStart)            once per process: a fresh run, or a resumed one (`start_round` > 0, `history` holds
                                   the metrics lines already logged, `ledger` the bytes already moved)
    phase_start(round, index, phase, clients)
    client_done(client_id)
    phase_end(line, moved)         `line` is the phase's metrics.jsonl line; `moved` its bytes per direction and module
    round_end(round, totals)       after each completed round: cumulative bytes, the round's own bytes, wall seconds
    evaluated(line)                an evaluation's metrics.jsonl line (round -1: the untrained model)
    checkpoint(round, path)        the round's checkpoint is on disk (a logger may flush here)
    run_end(RunEnd)                summary.json is written (finish_run)
    run_aborted(error)             the run ended by an exception or an interrupt instead (RunPaused: to be continued)
    close()                        always last

An observer never changes what a run computes: it gets copies of the lines, and a run with observers is bitwise the run
without. An observer that raises during the run is switched off with one warning on stderr (metrics.jsonl still holds
everything); one that raises in `run_start` stops the run before anything is trained, as a bad flag would.
"""

from __future__ import annotations

import copy
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping


EVENTS = ("run_start", "phase_start", "client_done", "phase_end", "round_end", "evaluated", "checkpoint", "run_end",
          "run_aborted", "close")


class RunPaused(Exception):
    """The run stops here to be continued by a later process (a drop server's `--once` step waiting for robots):
    observers hear it as `run_aborted(error)` with this type, and a logger keeps its run open rather than failed."""


@dataclass(frozen=True)
class RunStart:
    """What an observer is told when a run (or a resumed run) starts."""
    config: dict                     # the resolved config, as config.toml holds it
    run_dir: Path | None
    modules: tuple[str, ...]         # the partition's module names, in order
    strategy: str                    # the strategy's label ("adaptive zeta=2")
    codec: dict                      # Federation.codec_summary()
    clients: int
    rounds: int
    start_round: int = 0             # 0: a fresh run; else the round a resumed run continues from
    history: tuple[dict, ...] = ()   # metrics lines already logged (a resumed run's), oldest first
    ledger: Any = None               # the run's CommLedger as of the start (rows of the history's phases)
    primary_metric: str = ""
    vocabulary: dict | None = None   # the task's names for its results (Vocabulary.to_json)

    @property
    def resumed(self) -> bool:
        return self.start_round > 0 or bool(self.history)


@dataclass(frozen=True)
class RunEnd:
    """What an observer is told when the run is over and summary.json is written."""
    summary: dict
    run_dir: Path | None
    lines: tuple[dict, ...] = ()     # every metrics line of the run
    ledger: Any = None               # the final CommLedger
    modules: tuple[str, ...] = ()
    primary_metric: str = ""


class Observer:
    """Base class: every event is a no-op, so an observer implements only what it needs."""

    #: the name used in warnings ("observer tensorboard failed ...")
    name: str = "observer"

    def run_start(self, run: RunStart) -> None: ...

    def phase_start(self, round: int, phase_index: int, phase: Any, clients: int) -> None: ...

    def client_done(self, client_id: int) -> None: ...

    def phase_end(self, line: dict, moved: Mapping[str, Mapping[str, int]]) -> None: ...

    def round_end(self, round: int, totals: dict) -> None: ...

    def evaluated(self, line: dict) -> None: ...

    def checkpoint(self, round: int, path: Path) -> None: ...

    def run_end(self, end: RunEnd) -> None: ...

    def run_aborted(self, error: BaseException) -> None: ...

    def close(self) -> None: ...


def moved_bytes(rows: Iterable[Any]) -> dict[str, dict[str, int]]:
    """{direction: {module: bytes}} of ledger rows (one phase's)."""
    out: dict[str, dict[str, int]] = {}
    for r in rows:
        d = out.setdefault(r.direction, {})
        d[r.module] = d.get(r.module, 0) + r.bytes
    return out


class Observers:
    """The run's observers, called in order. `strict` (contract checks, tests): an observer's exception propagates
    instead of switching it off."""

    def __init__(self, observers: Iterable[Observer] = (), strict: bool = False):
        self.items: list[Observer] = []
        self.strict = strict
        self._off: set[int] = set()
        for o in observers:
            self.add(o)

    def add(self, observer: Observer) -> None:
        missing = [e for e in EVENTS if not callable(getattr(observer, e, None))]
        if missing:
            raise TypeError(f"observer {observer!r} lacks {', '.join(missing)}; subclass modfl.core.observer.Observer")
        self.items.append(observer)

    def __iter__(self):
        return iter(self.items)

    def __len__(self) -> int:
        return len(self.items)

    def emit(self, event: str, *args: Any) -> None:
        for i, o in enumerate(self.items):
            if i in self._off:
                continue
            # each observer gets its own copies: one that edits a line cannot change the next one's, or the run's
            own = copy.deepcopy(args) if event in ("phase_end", "evaluated", "round_end") else args
            try:
                getattr(o, event)(*own)
            except Exception as e:
                if self.strict or event == "run_start":
                    raise               # a logger that cannot start refuses the run, as a bad flag would
                self._switch_off(i, o, event, e)

    def _switch_off(self, i: int, o: Observer, event: str, e: BaseException) -> None:
        self._off.add(i)
        name = getattr(o, "name", type(o).__name__)
        print(f"warning: observer {name} failed in {event} ({type(e).__name__}: {e}); it is off for the rest of "
              "the run (metrics.jsonl holds everything)", file=sys.stderr)
        try:
            o.close()
        except Exception:
            pass

    def close(self) -> None:
        """close() on every observer (also the switched-off ones were closed when switched off)."""
        for i, o in enumerate(self.items):
            if i not in self._off:
                try:
                    o.close()
                except Exception as e:
                    if self.strict:
                        raise
                    print(f"warning: observer {getattr(o, 'name', type(o).__name__)} failed to close ({e})",
                          file=sys.stderr)
        self._off = set(range(len(self.items)))     # closed once

