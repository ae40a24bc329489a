"""State-dict operations by module.

A "state" here is an ordered mapping key -> tensor (a model's state_dict). Selections return views of the same tensors
(no copy of the rest of the model); `delta` and `apply_delta` touch only the keys they are given.
"""

from __future__ import annotations

from typing import Iterable, Mapping

import torch

from modfl.core.partition import ModulePartition, is_travelling

State = dict[str, torch.Tensor]


def select(state: Mapping[str, torch.Tensor], partition: ModulePartition, modules: Iterable[str]) -> State:
    """The travelling tensors of `modules`, by reference (no copy)."""
    return {k: state[k] for k in partition.keys_of(state, modules)}


def clone_state(state: Mapping[str, torch.Tensor]) -> State:
    return {k: v.detach().clone() for k, v in state.items()}


def delta(after: Mapping[str, torch.Tensor], before: Mapping[str, torch.Tensor], keys: Iterable[str]) -> State:
    """w_after - w_before for `keys`, in float32 or wider (the update a client uploads)."""
    return {k: (after[k].detach() - before[k].detach()) for k in keys}


def apply_delta(state: dict[str, torch.Tensor], update: Mapping[str, torch.Tensor]) -> None:
    """state[k] += update[k] in place for the update's keys only."""
    for k, d in update.items():
        state[k].add_(d.to(state[k].dtype))


VARIANCE_SUFFIX = "running_var"     # torch BatchNorm's running variance buffers


def clamp_variances(state: dict[str, torch.Tensor], keys) -> None:
    """A running variance is a variance: after the server adds an aggregate, one below 0 is set to 0. Only a
    noised (DP), lossy-coded or attacked aggregate can push one there (the mean of clients' variances cannot); a
    negative one makes BatchNorm in eval mode (evaluation, and the frozen modules of phase 2) output NaN. Under DP this
    is post-processing of the release: it costs no privacy."""
    for k in keys:
        if k.endswith(VARIANCE_SUFFIX) and k in state and state[k].is_floating_point():
            state[k].clamp_(min=0)


def nbytes(tensors: Mapping[str, torch.Tensor]) -> int:
    return int(sum(t.numel() * t.element_size() for t in tensors.values()))


def travelling_keys(state: Mapping[str, torch.Tensor]) -> list[str]:
    return [k for k, v in state.items() if is_travelling(v)]


def states_equal(a: Mapping[str, torch.Tensor], b: Mapping[str, torch.Tensor], keys: Iterable[str] | None = None) -> bool:
    """Bitwise equality of the given keys (all of a's keys by default)."""
    for k in (a.keys() if keys is None else keys):
        if a[k].shape != b[k].shape or a[k].dtype != b[k].dtype or not torch.equal(a[k], b[k]):
            return False
    return True
