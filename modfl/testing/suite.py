"""One call per plugin kind that runs every applicable check (what a plugin's own test suite usually wants)."""

from __future__ import annotations

from typing import Any, Mapping

import torch
from torch import nn

from modfl.core.plugins import ModelSpec, StrategySpec, TaskSpec
from modfl.testing.model_checks import check_frozen_modules_unchanged, check_model
from modfl.testing.spec_checks import check_spec
from modfl.testing.strategy_checks import check_state_roundtrip, check_strategy
from modfl.testing.task_checks import check_task, check_task_reproducible


def check_model_plugin(model_spec: ModelSpec, task_spec: TaskSpec, presets: tuple[str, ...] | None = None,
                       num_clients: int = 2, seed: int = 0, task_knobs: Mapping[str, Any] | None = None) -> None:
    """Spec, model, task, frozen-module and reproducibility checks for a model and the task it serves."""
    check_spec(model_spec)
    check_spec(task_spec)
    if model_spec.task != task_spec.name:
        raise AssertionError(f"model {model_spec.name!r} serves task {model_spec.task!r}, not {task_spec.name!r}")
    knobs = dict(task_knobs or {})
    check_task_reproducible(task_spec.factory, num_clients=num_clients, seed=seed, **knobs)
    torch.manual_seed(seed)
    task = task_spec.factory(num_clients=num_clients, seed=seed, **knobs)
    for preset in presets or model_spec.presets:
        torch.manual_seed(seed)
        model: nn.Module = model_spec.factory(preset)
        check_model(model, task)
        check_task(task, model, seed=seed)
        check_frozen_modules_unchanged(model, task)


def check_strategy_plugin(strategy_spec: StrategySpec, params: Mapping[str, Any] | None = None,
                          model: nn.Module | None = None, rounds: int = 4, strict_sync: bool = True) -> None:
    """Spec, phase-consistency, determinism, cost-estimate and resume checks for a strategy with `params`."""
    check_spec(strategy_spec)
    p = dict(params or {})
    make = lambda: strategy_spec.factory(**p)  # noqa: E731 - a fresh instance per call is the point
    check_strategy(make, model, rounds=rounds, strict_sync=strict_sync)
    check_state_roundtrip(make, model, rounds=rounds + 1)
