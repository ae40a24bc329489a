"""Communication accounting: the ledger of a short real run against what the strategy announced."""

from __future__ import annotations

from torch import nn

from modfl.core.ledger import CommLedger
from modfl.core.task import Task
from modfl.testing.harness import build_federation
from modfl.testing.estimate import compare_estimate
from modfl.testing.strategy_checks import StrategyFactory
from modfl.testing.violation import Findings


def check_cost_matches_ledger(make_strategy: StrategyFactory, model: nn.Module, task: Task, rounds: int = 2,
                              local_epochs: int = 1, seed: int = 0) -> CommLedger:
    """Train `rounds` real rounds (in memory) and compare the ledger with `estimate_cost()`.

    Exact estimates must equal the bytes moved; bounded ones must contain them (a strategy that returns None is not
    checked). Returns the ledger for further assertions.
    """
    f = Findings("cost vs ledger")
    strategy = make_strategy()
    fed = build_federation(model, task, strategy, rounds=rounds, seed=seed, local_epochs=local_epochs)
    announced = make_strategy()
    announced.setup(fed.ctx)
    est = announced.estimate_cost(fed.ctx)
    summary = fed.run()
    if summary["rounds_completed"] != rounds:
        f.add(f"the run completed {summary['rounds_completed']} of {rounds} rounds ({summary['stopped']})")
    actual = fed.ledger.total()
    compare_estimate(est, actual, rounds, f, f"the ledger of a real {rounds}-round run on {task.num_clients} clients")
    f.raise_if_any()
    return fed.ledger
