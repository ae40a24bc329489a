"""Task contract: client datasets, collate and evaluation behave, and the data are a pure function of the seed."""

from __future__ import annotations

import math
import random
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from modfl.core.seeding import derive_seed, seed_everything
from modfl.core.statedict import clone_state, states_equal
from modfl.core.task import Task
from modfl.testing.violation import Findings, short


def check_task(task: Task, model: nn.Module, seed: int = 0) -> None:
    """Check a Task instance with a model that serves it.

    Finds: no clients or empty client datasets; a batch_size below 1; splits that are not a non-empty tuple of names;
    a summary_split that is neither None nor a name;
    evaluate() results that lack the primary metric, are not finite numbers, differ between two calls under the same
    seed (the federation seeds evaluation per round, so results must depend on nothing else), or change the model.
    """
    f = Findings(f"task contract ({type(task).__name__})")
    n = task.num_clients
    if not isinstance(n, int) or n < 1:
        f.add(f"num_clients is {n!r}; it must be a positive int")
        f.raise_if_any()
    empty = [c for c in range(n) if len(task.client_dataset(c)) == 0]
    if empty:
        f.add(f"client(s) {short(empty)} have no samples; every client needs at least one (|D_c| weighs its update)")
    if not isinstance(task.batch_size, int) or task.batch_size < 1:
        f.add(f"batch_size is {task.batch_size!r}; it must be a positive int")
    splits = _check_vocabulary(task, f)
    before = clone_state(model.state_dict())
    model.eval()
    for split in splits:
        results = []
        for _ in range(2):
            seed_everything(derive_seed(seed, "eval", 0))
            try:
                with torch.no_grad():
                    results.append(task.evaluate(model, split))
            except Exception as e:
                f.add(f"evaluate(model, {split!r}) raised {type(e).__name__}: {e}")
                break
        if len(results) < 2:
            continue
        res = results[0]
        if not isinstance(res, dict):
            f.add(f"evaluate(model, {split!r}) returned {type(res).__name__}; it must return a dict name -> float")
            continue
        if task.primary_metric not in res:
            f.add(f"evaluate(model, {split!r}) has no {task.primary_metric!r} (the task's primary_metric); "
                  f"it returned {short(res)}")
        for k, v in res.items():
            try:
                fv = float(v)
            except (TypeError, ValueError):
                f.add(f"metric {split}/{k} is {type(v).__name__}, not a number")
                continue
            if not math.isfinite(fv):
                f.add(f"metric {split}/{k} is {fv}; report finite numbers")
        if not _same(results[0], results[1]):
            f.add(f"evaluate(model, {split!r}) gives different results on two calls with the same seed "
                  f"({results[0]} vs {results[1]}); draw evaluation randomness from a generator seeded by the task")
    if not states_equal(before, model.state_dict()):
        f.add("evaluate() changed the model's state; evaluation must not train or update buffers")
        model.load_state_dict(before)
    f.raise_if_any()


def _check_vocabulary(task: Task, f: Findings) -> tuple[str, ...]:
    """The task's splits (raising when they are unusable) and its summary split."""
    splits = task.splits
    if not isinstance(splits, tuple) or not splits or not all(isinstance(s, str) and s for s in splits):
        f.add(f"splits is {splits!r}; it must be a non-empty tuple of split names")
        f.raise_if_any()
    summary = getattr(task, "summary_split", None)
    if summary is not None and not (isinstance(summary, str) and summary):
        f.add(f"summary_split is {summary!r}; it must be None or the name of the split that ranks methods")
    return splits


def check_task_reproducible(factory: Callable[..., Task], num_clients: int = 3, seed: int = 0,
                            **knobs: Any) -> None:
    """Build the task twice from the same seed and require identical client data.

    Resuming a run rebuilds the task from the stored config; data drawn from an unseeded generator (or numpy's or
    random's global one) would give the resumed run other samples than the interrupted one had.
    """
    f = Findings("task reproducibility")
    builds = []
    for disturb in (0, 12345):
        # as modfl.session does: torch's global generator is seeded with the run seed before the task is built;
        # numpy's and random's are not, so a task must not draw from them
        torch.manual_seed(seed)
        np.random.seed(seed + disturb)
        random.seed(seed + disturb)
        builds.append(factory(num_clients=num_clients, seed=seed, **knobs))
    a, b = builds
    if a.num_clients != num_clients or b.num_clients != num_clients:
        f.add(f"factory(num_clients={num_clients}) built a task with {a.num_clients} clients")
        f.raise_if_any()
    for c in range(num_clients):
        da, db = a.client_dataset(c), b.client_dataset(c)
        if len(da) != len(db):
            f.add(f"client {c} has {len(da)} samples in one build and {len(db)} in another with the same seed")
            continue
        idx = sorted({0, len(da) // 2, len(da) - 1})
        if not all(_same(da[i], db[i]) for i in idx):
            f.add(f"client {c}'s samples differ between two builds with seed {seed}; draw the data from a generator "
                  "seeded by the task's seed (torch.Generator().manual_seed(seed)), not numpy's or random's global RNG")
    f.raise_if_any()


def _same(a: Any, b: Any) -> bool:
    """Bitwise equality of nested tensors / arrays / numbers / containers."""
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and a.shape == b.shape
                and a.dtype == b.dtype and torch.equal(a, b))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and np.array_equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b
