"""Partition contract: every state-dict key belongs to exactly one module, and the partition survives a checkpoint."""

from __future__ import annotations

from typing import Mapping

import torch
from torch import nn

from modfl.core.partition import ModulePartition, is_travelling
from modfl.errors import PartitionError
from modfl.testing.violation import Findings, short


def check_partition(model: nn.Module | None = None, *, partition: ModulePartition | None = None,
                    state: Mapping[str, torch.Tensor] | None = None) -> ModulePartition:
    """Check a model's `partition()` against its `state_dict()` (or a given partition against a given state).

    Finds: a partition() that is not a ModulePartition, changes between calls or does not survive JSON (checkpoints
    store it that way); keys that no module or several modules claim; modules that own no travelling tensor (nothing
    of them would ever be exchanged, so module-wise strategies would select an empty set). Returns the partition.
    """
    f = Findings("partition contract")
    if model is not None:
        partition = model.partition()
        if not isinstance(partition, ModulePartition):
            f.add(f"{type(model).__name__}.partition() returned {type(partition).__name__}, expected a "
                  "modfl.core.partition.ModulePartition (build it with ModulePartition.from_prefixes)")
            f.raise_if_any()
        again = model.partition()
        if again != partition:
            f.add(f"{type(model).__name__}.partition() gives a different partition on a second call "
                  f"({partition!r} then {again!r}); it must be a pure function of the model's structure")
        if state is None:
            state = model.state_dict()
    if partition is None or state is None:
        raise TypeError("check_partition needs a model, or both partition= and state=")
    try:
        restored = ModulePartition.from_json(partition.to_json())
        if restored != partition:
            f.add("the partition changes when written to JSON and read back (checkpoints store it that way)")
    except PartitionError as e:
        f.add(f"the partition cannot be read back from its JSON form: {e}")
    try:
        assigned = partition.assign(state.keys())
    except PartitionError as e:
        f.add(f"{e}; give every state-dict key (parameters and buffers) exactly one owning prefix, and end prefixes "
              "with '.' so 'head.' does not also claim 'head2.weight'")
        f.raise_if_any()
    prefixes = {m.name: list(m.prefixes) for m in partition.modules}
    for name, keys in assigned.items():
        travelling = [k for k in keys if is_travelling(state[k])]
        if not keys:
            f.add(f"module {name!r} owns no state-dict key (its prefixes {prefixes[name]} "
                  "match nothing); drop it or fix the prefix")
        elif not travelling:
            f.add(f"module {name!r} owns only integer tensors ({short(keys)}), which never travel; it could never be "
                  "exchanged, so merge it into a module with parameters")
    f.raise_if_any()
    return partition
