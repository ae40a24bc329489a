"""Strategy contract: consistent phases, deterministic decisions, resumable state, an honest cost estimate.

All checks drive the strategy with `StrategyDriver` (synthetic updates, real aggregation) - a strategy is pure server
logic, so none of this needs a model to train. The model only supplies the partition and tensor sizes; by default
the built-in `toy` model.
"""

from __future__ import annotations

import json
from typing import Callable, Mapping

from torch import nn

from modfl.core import plugins
from modfl.core.strategy import Strategy
from modfl.testing.driver import PhaseRecord, StrategyDriver, phase_difference
from modfl.testing.estimate import compare_estimate
from modfl.testing.violation import Findings

StrategyFactory = Callable[[], Strategy]


def default_model() -> nn.Module:
    """The built-in five-module `toy` model (tiny preset): partition and sizes for strategy checks."""
    return plugins.load("models", "toy").factory("tiny")


def _driver(model: nn.Module | None, f: Findings, **kw) -> StrategyDriver:
    model = model if model is not None else default_model()
    return StrategyDriver.for_model(model, findings=f, **kw)


def _run(make: StrategyFactory, driver: StrategyDriver, f: Findings, json_state: bool) -> list[PhaseRecord] | None:
    s = make()
    for meth in ("setup", "begin_round", "end_phase", "state_dict", "load_state_dict", "estimate_cost", "label"):
        if not callable(getattr(s, meth, None)):
            f.add(f"the strategy has no {meth}() method; subclass modfl.core.strategy.Strategy")
            return None
    s.setup(driver.ctx)
    records: list[PhaseRecord] = []
    for r in range(driver.ctx.rounds):
        got = driver.run_round(s, r)
        if got is None:
            return None
        records.extend(got)
        if json_state:
            try:
                json.dumps(s.state_dict())
            except (TypeError, ValueError) as e:
                f.add(f"state_dict() after round {r} is not JSON-serialisable ({e}); checkpoints store it as JSON - "
                      "keep plain dicts, lists, str, int, float, bool and None in it")
                json_state = False
    return records


def check_strategy(make_strategy: StrategyFactory, model: nn.Module | None = None, *, num_clients: int = 4,
                   rounds: int = 4, local_epochs: int = 1, seed: int = 0, strict_sync: bool = True,
                   max_phases: int = 8, client_samples: Mapping[int, int] | None = None) -> list[PhaseRecord]:
    """Run a strategy for `rounds` rounds on synthetic updates and check its phases.

    `make_strategy` builds a fresh, configured instance (e.g. `lambda: NormSelect(zeta=2)`). Finds: phases that name
    unknown modules or keys, give a string where a tuple belongs, upload modules they do not train, request S_m without
    uploads, have bad local_epochs / clients / weighting; rounds that never end; clients whose uploaded update is based
    on a copy the server never sent (strict_sync); a state_dict() that JSON cannot hold; decisions that differ between
    two runs on the same inputs; an empty label(); and an estimate_cost() that disagrees with the bytes its own phases
    move (exact: equal; otherwise within [low, high]). Returns the phase records of the run.
    """
    f = Findings("strategy contract")
    kw = dict(num_clients=num_clients, rounds=rounds, local_epochs=local_epochs, seed=seed,
              client_samples=client_samples, strict_sync=strict_sync, max_phases=max_phases)
    driver = _driver(model, f, **kw)
    records = _run(make_strategy, driver, f, json_state=True)
    f.raise_if_any()
    assert records is not None
    again_driver = _driver(model, Findings("strategy contract (second run)"), **kw)
    again = _run(make_strategy, again_driver, again_driver.findings, json_state=False) or []
    first_diff = next(((a, b) for a, b in zip(records, again) if a.phase != b.phase), None)
    if len(again) != len(records) or first_diff is not None:
        detail = (f"round {first_diff[0].round} phase {first_diff[0].index}: {phase_difference(first_diff[0].phase, first_diff[1].phase)}"
                  if first_diff else f"{len(records)} phases then {len(again)}")
        f.add(f"two runs on identical inputs made different decisions ({detail}); a strategy must be a deterministic "
              "function of its parameters, the context and the results (seed any randomness from ctx.seed)")
    fresh = make_strategy()
    fresh.setup(driver.ctx)
    label = fresh.label()
    if not isinstance(label, str) or not label:
        f.add(f"label() returned {label!r}; return a short method name such as 't1' or 'a2'")
    compare_estimate(fresh.estimate_cost(driver.ctx), driver.total_bytes, rounds, f,
                    "the bytes its phases move on synthetic updates")
    f.raise_if_any()
    return records


def check_state_roundtrip(make_strategy: StrategyFactory, model: nn.Module | None = None, *, num_clients: int = 4,
                          rounds: int = 5, local_epochs: int = 1, seed: int = 0, seeds: int = 3,
                          resume_after: tuple[int, ...] | None = None,
                          client_samples: Mapping[int, int] | None = None) -> None:
    """Resume from every round boundary and require the same next phases as the uninterrupted run.

    This is what `modfl train --resume` does: a fresh instance, setup(ctx), load_state_dict(JSON of the saved
    state_dict()), then the next rounds. Any decision input kept outside state_dict() (a reference norm, a counter,
    a history) makes the resumed run diverge, and this check names the first phase where it does. Forgotten state
    only shows when it changes a decision, so the check replays `seeds` different synthetic histories
    (driver seeds seed, seed+1, ...).
    """
    for s in range(seed, seed + seeds):
        _roundtrip_once(make_strategy, model, num_clients, rounds, local_epochs, s, resume_after, client_samples)


def _roundtrip_once(make_strategy, model, num_clients, rounds, local_epochs, seed, resume_after, client_samples):
    f = Findings("strategy state round-trip")
    kw = dict(num_clients=num_clients, rounds=rounds, local_epochs=local_epochs, seed=seed,
              client_samples=client_samples, strict_sync=False)
    driver = _driver(model, f, **kw)
    s = make_strategy()
    s.setup(driver.ctx)
    reference: dict[int, list[PhaseRecord]] = {}
    saved: dict[int, str] = {}
    for r in range(rounds):
        got = driver.run_round(s, r)
        f.raise_if_any()
        reference[r] = got or []
        try:
            saved[r] = json.dumps(s.state_dict())
        except (TypeError, ValueError) as e:
            f.add(f"state_dict() after round {r} is not JSON-serialisable ({e})")
            f.raise_if_any()
    points = resume_after if resume_after is not None else tuple(range(rounds - 1))
    for k in points:
        resumed = make_strategy()
        resumed.setup(driver.ctx)
        resumed.load_state_dict(json.loads(saved[k]))
        rdriver = _driver(model, Findings("strategy state round-trip (resumed)"), **kw)
        for r in range(k + 1, rounds):
            got = rdriver.run_round(resumed, r) or []
            want = reference[r]
            bad = next(((a, b) for a, b in zip(want, got) if a.phase != b.phase), None)
            if bad is not None or len(got) != len(want):
                detail = (f"phase {bad[0].index}: {phase_difference(bad[0].phase, bad[1].phase)}" if bad is not None
                          else f"{len(want)} phases uninterrupted, {len(got)} resumed")
                f.add(f"resumed after round {k} (driver seed {seed}), round {r} differs from the uninterrupted run ({detail}); "
                      "state_dict() must hold everything begin_round/end_phase decide from, and load_state_dict() "
                      "must restore it (JSON turns tuples into lists)")
                break
        if f:
            break
    f.raise_if_any()
