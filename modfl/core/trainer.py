"""ClientUpdate: local training of only the phase's modules (docs/architecture.md, sections "Local training"
and "Buffers").

Frozen means frozen: parameters outside the trained set get requires_grad=False (no gradient, and they are not handed
to the optimizer, so no optimizer state either), and every submodule whose own tensors all lie in frozen modules is put
in eval mode, so BatchNorm statistics and dropout there do not change. After an update, every tensor outside the trained
set is bitwise what it was.

Optimiser: Adam, lr 1e-3 (the paper's fixed rate), a fresh optimizer for each phase; one epoch is one pass over the
client's samples in an order drawn from a generator seeded by (run, round, phase, client).
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Sequence

import torch
from torch import nn

from modfl.core.partition import ModulePartition
from modfl.core.seeding import seed_everything
from modfl.errors import TrainingDiverged


@dataclass
class TrainStats:
    steps: int
    samples: int
    mean_loss: float
    seconds: float
    metrics: dict[str, float]


def trainable_keys(model: nn.Module, partition: ModulePartition, modules: Iterable[str],
                   keys: Iterable[str] | None = None) -> set[str]:
    """Parameter names that train in this phase: those of `modules` (or the explicit `keys`)."""
    if keys is not None:
        return set(keys)
    mods = set(modules)
    return {n for n, _ in model.named_parameters() if partition.module_of(n) in mods}


def freeze_except(model: nn.Module, trainable: set[str]) -> list[nn.Parameter]:
    """Set requires_grad and train/eval modes; returns the parameters to optimise."""
    params = []
    for n, p in model.named_parameters():
        p.requires_grad_(n in trainable)
        if n in trainable:
            params.append(p)
    model.train()
    for mname, sub in model.named_modules():
        own = [f"{mname}.{t}" if mname else t for t, _ in
               list(sub.named_parameters(recurse=False)) + list(sub.named_buffers(recurse=False))]
        if own:
            # a layer with state runs in train mode only if one of its parameters trains
            if not any(k in trainable for k in own):
                sub.eval()
        elif mname:
            # stateless layers (dropout, activations) follow the parameters below them; if nothing under them trains,
            # they are frozen too
            below = [f"{mname}.{n}" for n, _ in sub.named_parameters()]
            if below and not any(k in trainable for k in below):
                sub.eval()
    return params


def local_update(model: nn.Module, partition: ModulePartition, samples: Sequence[Any],
                 collate: Callable[[list[Any]], Any], train_modules: Sequence[str], epochs: int,
                 batch_size: int, seed: int, lr: float = 1e-3, device: str = "cpu",
                 train_keys: Sequence[str] | None = None) -> TrainStats:
    """Train `model` in place on `samples` for `epochs` epochs, updating only `train_modules` (or `train_keys`)."""
    gen = seed_everything(seed)
    # the model is a scratch module shared by every client: a gradient left from another client's phase must not
    # survive on a parameter that is frozen in this one
    for p in model.parameters():
        p.grad = None
    trainable = trainable_keys(model, partition, train_modules, train_keys)
    params = freeze_except(model, trainable)
    t0 = time.perf_counter()
    steps, nsamp, loss_sum = 0, 0, 0.0
    metric_sums: dict[str, float] = {}
    if not params or epochs <= 0 or len(samples) == 0:
        model.eval()
        return TrainStats(0, 0, float("nan"), 0.0, {})
    opt = torch.optim.Adam(params, lr=lr)
    for _ in range(epochs):
        order = torch.randperm(len(samples), generator=gen).tolist()
        for i in range(0, len(order), batch_size):
            batch = collate([samples[j] for j in order[i:i + batch_size]])
            batch = _to_device(batch, device)
            loss, metrics = _finite_loss(model, batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            steps += 1
            nb = len(order[i:i + batch_size])
            nsamp += nb
            loss_sum += float(loss.detach()) * nb
            for k, v in metrics.items():
                metric_sums[k] = metric_sums.get(k, 0.0) + float(v) * nb
    seconds = time.perf_counter() - t0
    for p in model.parameters():
        p.requires_grad_(True)
    model.eval()
    return TrainStats(steps, nsamp, loss_sum / max(nsamp, 1), seconds,
                      {k: v / max(nsamp, 1) for k, v in metric_sums.items()})


# torch's words for a refusal of non-finite values (`inf`, `nan`, "non-finite"), as whole words: not "infer", "info"
_NON_FINITE = re.compile(r"\b(nan|inf)\b|non-finite|not finite", re.IGNORECASE)
DIVERGED_HINT = ("the model this client started from has diverged; lower --lr or the DP noise (--noise-multiplier; "
                 "its std is z x --clip), or use a robust --aggregate")


def _finite_loss(model: nn.Module, batch: Any):
    """model.training_loss(batch), refusing non-finite values in one line: a NaN loss, or torch's own refusal of one
    (e.g. `multinomial` on NaN probabilities), means the starting model diverged, not a bug in this batch."""
    try:
        loss, metrics = model.training_loss(batch)
    except RuntimeError as e:
        text = str(e).splitlines()[0] if str(e) else type(e).__name__
        if not _NON_FINITE.search(text):
            raise
        raise TrainingDiverged(f"local training met non-finite values ({text[:120]}); {DIVERGED_HINT}") from None
    if not torch.isfinite(loss.detach()).all():
        raise TrainingDiverged(f"local training's loss is {float(loss.detach())}; {DIVERGED_HINT}")
    return loss, metrics


def _to_device(batch: Any, device: str) -> Any:
    if device == "cpu":
        return batch
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: _to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(_to_device(v, device) for v in batch)
    return batch
