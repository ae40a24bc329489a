"""Observer plugins: the contract every observer keeps (docs/plugins.md, "Observers") — it hears every event of a
real (toy) run without raising, and the run it watched is bitwise the run without it."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any, Callable, Mapping

import torch

from modfl.core import plugins
from modfl.core.observer import EVENTS, Observer, Observers, RunEnd
from modfl.core.plugins import ObserverSpec
from modfl.testing.harness import build_federation
from modfl.testing.violation import Findings


class _Recorder(Observer):
    """Which events reached the observer after the one under test."""
    name = "recorder"

    def __init__(self) -> None:
        self.events: list[str] = []
        for e in EVENTS:
            setattr(self, e, self._recording(e))

    def _recording(self, event: str):
        def record(*args):
            self.events.append(event)
        return record


def _toy_run(run_dir: Path, observers: list[Observer], rounds: int, config: Mapping[str, Any]):
    torch.manual_seed(0)
    model = plugins.load("models", "toy").factory("tiny")
    task = plugins.load("tasks", "toy").factory(num_clients=2, seed=0, samples_per_client=24)
    strategy = plugins.load("strategies", "adaptive").factory(zeta=2)
    fed = build_federation(model, task, strategy, rounds=rounds, run_dir=run_dir, eval_every=1)
    fed.observers = Observers(observers, strict=True)
    fed.config = dict(config)
    fed.run()
    fed.save_final()
    end = RunEnd(summary=fed.summary(), run_dir=run_dir, lines=tuple(fed.metrics_lines), ledger=fed.ledger,
                 modules=tuple(fed.partition.names), primary_metric=task.primary_metric)
    fed.observers.emit("run_end", end)
    fed.observers.close()
    return fed


def check_observer(make: Callable[[], Observer], rounds: int = 2) -> None:
    """An observer built by `make()`. Finds: not a `modfl.core.observer.Observer`; an event that raises (a real run
    would switch the observer off); a run whose model, metrics or ledger differ from the same run without it (an
    observer must only watch); a second `close()` that raises."""
    f = Findings("observer")
    obs = make()
    if not isinstance(obs, Observer):
        f.add(f"the factory must return a modfl.core.observer.Observer, not {type(obs).__name__}")
        f.raise_if_any()
    f.check = f"observer {getattr(obs, 'name', type(obs).__name__)!r}"
    config = {"run": {"seed": 0, "name": "check", "log": []}, "model": {"name": "toy", "preset": "tiny"},
              "strategy": {"name": "adaptive", "zeta": 2}, "log": {}}
    with tempfile.TemporaryDirectory() as tmp:
        base = _toy_run(Path(tmp) / "without", [], rounds, config)
        rec = _Recorder()
        try:
            watched = _toy_run(Path(tmp) / "with", [obs, rec], rounds, config)
        except Exception as e:
            f.add(f"an event raised {type(e).__name__}: {e}; an observer must not raise (a real run switches it "
                  "off and warns)")
            f.raise_if_any()
        for k, v in base.global_state.items():
            if not torch.equal(v, watched.global_state[k]):
                f.add(f"the watched run's model differs at {k}: an observer must not change the run (it may not "
                      "touch the model, the transport or the random state)")
                break
        strip = lambda lines: [{k: v for k, v in ln.items() if k not in ("wall_s", "compute_s")} for ln in lines]  # noqa: E731
        if strip(base.metrics_lines) != strip(watched.metrics_lines):
            f.add("the watched run's metrics lines differ from the run without the observer")
        if base.ledger.rows != watched.ledger.rows:
            f.add("the watched run's ledger differs from the run without the observer")
        missing = [e for e in EVENTS if e not in ("run_aborted",) and e not in rec.events]
        if missing:
            f.add(f"events {missing} never reached the next observer (internal error in the check's run)")
        try:
            obs.close()
        except Exception as e:
            f.add(f"close() raised {type(e).__name__} when called a second time; make it idempotent")
    f.raise_if_any()


def check_observer_plugin(spec: ObserverSpec, options: Mapping[str, Any] | None = None, rounds: int = 2) -> None:
    """The spec (name, description, params), that the modules it `requires` import, and the observer it builds with
    `options` (its declared params' defaults otherwise)."""
    from modfl.testing.spec_checks import check_spec
    import importlib.util
    check_spec(spec)
    f = Findings(f"observer plugin {spec.name!r}")
    for m in spec.requires:
        if importlib.util.find_spec(m) is None:
            f.add(f"requires {m!r}, which does not import here; install it ({spec.install or 'pip install ' + m})")
    f.raise_if_any()
    opts = {p.name: p.default for p in spec.params}
    opts.update(options or {})
    check_observer(lambda: spec.factory(**opts), rounds=rounds)
