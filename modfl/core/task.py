"""The Task and Model contracts.

A Task owns data and evaluation for one problem (grasp pose detection, the toy task, a plugin's robot task): it gives
each client its dataset, collates samples into batches, and evaluates a model on a named split. A Model is an
`nn.Module` that also provides `partition()`, `training_loss(batch)` and `predict(batch)`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, Protocol, Sequence, runtime_checkable

import torch
from torch import nn

from modfl.core.partition import ModulePartition


@runtime_checkable
class FLModel(Protocol):
    def partition(self) -> ModulePartition: ...
    def training_loss(self, batch: Any) -> tuple[torch.Tensor, dict[str, float]]: ...
    def predict(self, batch: Any) -> Any: ...


class Task(ABC):
    """Data and evaluation of one learning problem, already partitioned into clients."""

    #: the task's vocabulary (modfl.core.vocabulary): the evaluation splits it knows, in the order tables show them;
    #: the metric that summarises a split (higher is better); and the split whose metric ranks methods - an
    #: aggregate entry `evaluate_splits` adds after the splits, or one of them (None: the last split)
    splits: tuple[str, ...] = ("test",)
    primary_metric: str = "score"
    summary_split: str | None = None
    batch_size: int = 1

    @abstractmethod
    def client_dataset(self, client_id: int) -> Sequence[Any]:
        """The samples of one client (an indexable sequence); len() is the client's |D_c|."""

    @property
    @abstractmethod
    def num_clients(self) -> int: ...

    def collate(self, samples: list[Any]) -> Any:
        return torch.utils.data.default_collate(samples)

    @abstractmethod
    def evaluate(self, model: nn.Module, split: str) -> dict[str, float]:
        """Metrics of `model` on `split`; must include `primary_metric`."""

    def evaluate_splits(self, model: nn.Module, splits: Sequence[str]) -> dict[str, dict[str, float]]:
        """Metrics per split; a task may add aggregate entries (its `summary_split`, e.g. a mean over the splits)."""
        return {s: self.evaluate(model, s) for s in splits}

    def describe(self) -> dict[str, Any]:
        """What to record in the run config about the data (e.g. the client partition)."""
        return {}
