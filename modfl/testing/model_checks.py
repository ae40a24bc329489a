"""Model contract: the FLModel methods behave, gradients reach every module, and frozen modules stay frozen."""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import torch
from torch import nn

from modfl.core.partition import ModulePartition
from modfl.core.statedict import clone_state
from modfl.core.task import Task
from modfl.core.trainer import local_update
from modfl.testing.partition_checks import check_partition
from modfl.testing.violation import Findings, short


def first_batch(task: Task, client: int = 0, size: int | None = None) -> Any:
    """A collated batch of the first samples of one client (what local training feeds the model)."""
    ds = task.client_dataset(client)
    n = min(len(ds), size or max(task.batch_size, 2))
    return task.collate([ds[i] for i in range(n)])


def check_model(model: nn.Module, task: Task, client: int = 0) -> None:
    """Check the FLModel contract on one real batch of `task`.

    Finds: missing methods; a partition that does not cover the state dict once; a training_loss that does not return
    (scalar tensor with grad, dict of finite floats); a module whose parameters get no gradient from the loss (it could
    never learn, and module-wise strategies would waste a phase on it); parameters created with requires_grad=False
    (the trainer decides per phase what trains and would train them anyway); a predict() that fails.
    The model's state is restored afterwards.
    """
    f = Findings(f"model contract ({type(model).__name__})")
    for meth in ("partition", "training_loss", "predict"):
        if not callable(getattr(model, meth, None)):
            f.add(f"the model has no {meth}() method; models implement partition(), training_loss(batch) and "
                  "predict(batch) (modfl.core.task.FLModel)")
    if not isinstance(model, nn.Module):
        f.add(f"the model is a {type(model).__name__}, not a torch.nn.Module")
    f.raise_if_any()
    partition = check_partition(model)
    fixed = [n for n, p in model.named_parameters() if not p.requires_grad]
    if fixed:
        f.add(f"parameter(s) {short(fixed)} have requires_grad=False, but the trainer sets requires_grad per phase and "
              "would train them; keep fixed tensors as buffers (register_buffer) instead")
    saved = clone_state(model.state_dict())
    try:
        _check_loss_and_grads(model, task, client, partition, f)
        model.eval()
        with torch.no_grad():
            try:
                pred = model.predict(first_batch(task, client))
                if pred is None:
                    f.add("predict(batch) returned None; return the model's prediction (tensor or dict of tensors)")
            except Exception as e:
                f.add(f"predict(batch) raised {type(e).__name__}: {e}")
    finally:
        model.zero_grad(set_to_none=True)
        model.load_state_dict(saved)
        model.eval()
    f.raise_if_any()


def _check_loss_and_grads(model: nn.Module, task: Task, client: int, partition: ModulePartition, f: Findings) -> None:
    model.train()
    model.zero_grad(set_to_none=True)
    try:
        out = model.training_loss(first_batch(task, client))
    except Exception as e:
        f.add(f"training_loss(batch) raised {type(e).__name__}: {e}")
        return
    if not (isinstance(out, tuple) and len(out) == 2):
        f.add(f"training_loss(batch) returned {type(out).__name__}; it must return (loss tensor, dict of metrics)")
        return
    loss, metrics = out
    if not isinstance(loss, torch.Tensor) or loss.numel() != 1 or not loss.is_floating_point():
        f.add("training_loss(batch)[0] must be a floating-point scalar tensor (the loss to minimise)")
        return
    if not bool(torch.isfinite(loss.detach()).all()):
        f.add(f"training_loss(batch) is not finite ({float(loss.detach())}) on the first batch of client {client}")
    if not isinstance(metrics, Mapping):
        f.add(f"training_loss(batch)[1] is a {type(metrics).__name__}; it must be a dict name -> float")
    else:
        for k, v in metrics.items():
            try:
                fv = float(v)
            except (TypeError, ValueError):
                f.add(f"metric {k!r} from training_loss is {type(v).__name__}, not a number")
                continue
            if not math.isfinite(fv):
                f.add(f"metric {k!r} from training_loss is {fv}; metrics must be finite numbers")
    if not loss.requires_grad:
        f.add("the loss does not require grad (was it computed under torch.no_grad() or detached?)")
        return
    loss.backward()
    for name in partition.names:
        params = [(n, p) for n, p in model.named_parameters() if partition.module_of(n) == name]
        if not params:
            continue
        if all(p.grad is None or not bool(p.grad.abs().sum() > 0) for _, p in params):
            f.add(f"module {name!r} gets no gradient from training_loss ({short(n for n, _ in params)}); a module that "
                  "cannot learn would stall every strategy that trains it - use it in the loss or drop it")


def check_frozen_modules_unchanged(model: nn.Module, task: Task, modules: Sequence[str] | None = None,
                                   client: int = 0, epochs: int = 1, max_samples: int = 32, seed: int = 0,
                                   lr: float = 1e-3) -> None:
    """Train one module at a time with `modfl.core.trainer.local_update` and require every other tensor to be
    bitwise unchanged (parameters and buffers alike), and the trained module to have changed.

    A frozen module must not move: strategies do not upload it, so any change would silently desynchronise clients
    from the server. Typical causes: calling .train() inside training_loss or forward (it re-enables BatchNorm
    statistics in frozen layers), updating buffers by hand, in-place edits of parameters.
    """
    f = Findings(f"frozen modules ({type(model).__name__})")
    partition = model.partition()
    mods = tuple(modules) if modules is not None else partition.names
    ds = task.client_dataset(client)
    samples = [ds[i] for i in range(min(len(ds), max_samples))]
    initial = clone_state(model.state_dict())
    try:
        for m in mods:
            model.load_state_dict(initial)
            local_update(model, partition, samples, task.collate, (m,), epochs, task.batch_size, seed, lr=lr)
            after = model.state_dict()
            moved_out = [k for k in initial if partition.module_of(k) != m and not torch.equal(initial[k], after[k])]
            moved_in = [k for k in initial if partition.module_of(k) == m and not torch.equal(initial[k], after[k])]
            if moved_out:
                frozen = sorted({partition.module_of(k) for k in moved_out}, key=partition.names.index)
                f.add(f"training only {m!r} changed frozen module(s) {', '.join(frozen)}: {short(moved_out)} "
                      f"(max |change| {_max_change(initial, after, moved_out):.3g}); frozen modules must stay bitwise "
                      "unchanged - do not call .train() or edit buffers/parameters in training_loss/forward")
            if not moved_in:
                f.add(f"training only {m!r} changed none of its tensors; its parameters get no gradient")
    finally:
        model.load_state_dict(initial)
        model.eval()
    f.raise_if_any()


def _max_change(a: Mapping[str, torch.Tensor], b: Mapping[str, torch.Tensor], keys: Sequence[str]) -> float:
    return max(float((b[k].double() - a[k].double()).abs().max()) if b[k].numel() else 0.0 for k in keys)
