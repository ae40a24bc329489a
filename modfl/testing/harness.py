"""Small federations for plugin tests, built from objects rather than from registered names.

A plugin author can test a model, task or strategy before (or without) installing its entry points. What is built
here is what `modfl train` builds - the same ClientRunner, in-memory transport and Federation loop - minus the run
directory and the CLI.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import torch
from torch import nn

from modfl.core import plugins
from modfl.core.federation import Federation
from modfl.core.partition import ModulePartition
from modfl.core.plan import build_context
from modfl.core.strategy import Strategy, StrategyContext
from modfl.core.task import Task
from modfl.core.transport import ClientRunner


def context_from_state(partition: ModulePartition, state: Mapping[str, torch.Tensor], num_clients: int,
                       rounds: int, local_epochs: int = 1, client_samples: Mapping[int, int] | None = None,
                       seed: int = 0) -> StrategyContext:
    """The StrategyContext the federation would hand a strategy for this model state (the same constructor,
    `modfl.core.plan.build_context`); client sample counts default to 10 + 3c."""
    samples = dict(client_samples) if client_samples is not None else {c: 10 + 3 * c for c in range(num_clients)}
    return build_context(partition, state, num_clients, samples, rounds, local_epochs, seed)


def context_for_model(model: nn.Module, num_clients: int = 4, rounds: int = 4, local_epochs: int = 1,
                      client_samples: Mapping[int, int] | None = None, seed: int = 0) -> StrategyContext:
    return context_from_state(model.partition(), model.state_dict(), num_clients, rounds, local_epochs,
                              client_samples, seed)


def build_federation(model: nn.Module, task: Task, strategy: Strategy, rounds: int, seed: int = 0,
                     local_epochs: int = 1, lr: float = 1e-3, run_dir: Path | None = None,
                     eval_every: int = 0) -> Federation:
    """A Federation over the in-memory transport, as `modfl train` assembles it (one shared scratch model)."""
    partition = model.partition()
    partition.validate(model.state_dict().keys())
    global_state = {k: v.detach().to("cpu").clone() for k, v in model.state_dict().items()}
    runners = [ClientRunner(c, task.client_dataset(c), task.collate, task.batch_size, model, partition,
                            global_state, seed, lr=lr) for c in range(task.num_clients)]
    transport = plugins.load("transports", "memory").factory(runners, None)   # in-process: factory(nodes, context)
    if run_dir is not None:
        (Path(run_dir) / "checkpoints").mkdir(parents=True, exist_ok=True)
    return Federation(model=model, task=task, strategy=strategy, transport=transport, partition=partition,
                      global_state=global_state, rounds=rounds, seed=seed, local_epochs=local_epochs,
                      run_dir=run_dir, eval_every=eval_every)
