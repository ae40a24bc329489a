"""Batching of per-sample dicts for the GPD model plugins (EconomicGrasp, GraspNet-baseline): the steps they share.

Each model keeps its own keys, error class and messages; this module only holds the one rule for turning a list of
samples into a batch (see each model's `collate.py` for its key table).
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import numpy as np
import torch


def _is_numeric_array(x: Any) -> bool:
    return isinstance(x, (np.ndarray, torch.Tensor)) and not (isinstance(x, np.ndarray) and x.dtype == object)


def collate_samples(samples: Sequence[dict], *, label_list_keys: Sequence[str], point_keys: Sequence[str],
                    tensor: Callable[[Any, str], torch.Tensor], error: type[Exception],
                    shape_mismatch: Callable[[str, set], str]) -> dict:
    """Stack per-sample dicts into a batch: point arrays become (B, N, ...) tensors, label lists stay per scene.

    `label_list_keys` hold per-object lists (kept per scene, each array made a tensor by `tensor(x, what)`); arrays of
    equal shape under other keys are stacked, and where they differ a key of `point_keys` raises
    `error(shape_mismatch(key, shapes))` while any other stays a per-scene list; non-arrays stay per-scene lists.
    """
    if not samples:
        raise error("cannot collate an empty list of samples")
    batch: dict[str, Any] = {}
    for key in samples[0]:
        values = [s.get(key) for s in samples]
        if key in label_list_keys:
            batch[key] = [[tensor(a, f"sample {i} {key}[{j}]") for j, a in enumerate(v)] for i, v in enumerate(values)]
        elif _is_numeric_array(values[0]):
            ts = [tensor(v, f"sample {i} {key}") for i, v in enumerate(values)]
            shapes = {tuple(t.shape) for t in ts}
            if len(shapes) > 1:
                if key in point_keys:
                    raise error(shape_mismatch(key, shapes))
                batch[key] = ts  # per-scene extras (e.g. object ids) stay a list
            else:
                batch[key] = torch.stack(ts)
        else:
            batch[key] = values
    return batch
