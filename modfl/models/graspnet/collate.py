"""Batching and validation of graspnet-baseline inputs (upstream `GraspNetDataset.get_data_label` keys).

N = points per cloud (the model's `num_points`), n_obj labelled objects per scene, Np_i label points of object i,
V x A x D = 300 x 12 x 4 the grasp grid.

| key                    | type / shape                 | dtype   | meaning                                              |
|------------------------|------------------------------|---------|------------------------------------------------------|
| `point_clouds`         | (N, 3)                       | float32 | points in metres, camera frame                       |
| `objectness_label`     | (N,)                         | integer | 1 on object points (seg > 0), else 0                 |
| `object_poses_list`    | list of n_obj (3, 4)         | float32 | object -> camera [R | t]                             |
| `grasp_points_list`    | list of (Np_i, 3)            | float32 | label points, object frame                           |
| `grasp_labels_list`    | list of (Np_i, V, A, D)      | float32 | min friction mu of the grasp; <= 0: none / colliding |
| `grasp_offsets_list`   | list of (Np_i, V, A, D, 3)   | float32 | (angle, depth, width) of the grasp                   |
| `grasp_tolerance_list` | list of (Np_i, V, A, D)      | float32 | tolerance label in m (0 where colliding)             |

Views are in the object's template order (the model re-indexes them to the camera). Only `point_clouds` is needed
for prediction. Other keys are carried along: arrays of equal shape are stacked, the rest stay per-scene lists.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

from modfl.errors import UserError
from modfl.models.batching import collate_samples

LABEL_LIST_KEYS = ("object_poses_list", "grasp_points_list", "grasp_labels_list", "grasp_offsets_list",
                   "grasp_tolerance_list")
TRAIN_KEYS = ("point_clouds", "objectness_label") + LABEL_LIST_KEYS
POINT_KEYS = ("point_clouds", "objectness_label")


class GraspNetInputError(UserError):
    """A graspnet batch is missing a key or holds a wrongly shaped / non-finite array."""


def _tensor(x: Any, what: str) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x
    if isinstance(x, np.ndarray) and x.dtype != object:
        return torch.from_numpy(np.ascontiguousarray(x))
    raise GraspNetInputError(f"{what} must be a numeric numpy array or torch tensor, got {type(x).__name__}")


def collate(samples: Sequence[dict]) -> dict:
    """Stack per-sample dicts into a batch: point arrays become (B, N, ...) tensors, label lists stay per scene."""
    return collate_samples(samples, label_list_keys=LABEL_LIST_KEYS, point_keys=POINT_KEYS, tensor=_tensor,
                           error=GraspNetInputError, shape_mismatch=_shape_mismatch)


def _shape_mismatch(key: str, shapes: set) -> str:
    return (f"samples disagree on the shape of {key!r}; sample every scene to the "
            f"same number of points (the model's num_points)")


def check_points(batch: dict) -> torch.Tensor:
    """The (B, N, 3) float cloud of a batch, or a one-line error saying what is wrong with it."""
    if "point_clouds" not in batch:
        raise GraspNetInputError("batch has no 'point_clouds'; give a (B, N, 3) float tensor")
    pc = _tensor(batch["point_clouds"], "point_clouds")
    if pc.ndim == 2 and pc.shape[-1] == 3:
        pc = pc.unsqueeze(0)
    if pc.ndim != 3 or pc.shape[-1] != 3 or pc.shape[0] == 0 or pc.shape[1] == 0:
        raise GraspNetInputError(f"point_clouds has shape {tuple(pc.shape)}, expected a non-empty (B, N, 3)")
    if not pc.is_floating_point():
        raise GraspNetInputError(f"point_clouds has dtype {pc.dtype}, expected a float type")
    if not bool(torch.isfinite(pc).all()):
        raise GraspNetInputError("point_clouds holds non-finite (NaN/inf) points; drop invalid depth pixels first")
    return pc


def check_labels(batch: dict, num_points: int, grid: tuple[int, int, int]) -> None:
    missing = [k for k in TRAIN_KEYS if k not in batch]
    if missing:
        raise GraspNetInputError(f"training batch lacks {', '.join(missing)}; read the root with "
                                 f"label_format='graspnet' (see modfl/models/graspnet/collate.py)")
    b = len(batch["point_clouds"])
    obj = _tensor(batch["objectness_label"], "objectness_label")
    if obj.shape[:2] != (b, num_points):
        raise GraspNetInputError(f"objectness_label has shape {tuple(obj.shape)}, expected ({b}, {num_points})")
    for key in LABEL_LIST_KEYS:
        if len(batch[key]) != b:
            raise GraspNetInputError(f"{key} has {len(batch[key])} scenes, the cloud has {b}")
    for i in range(b):
        n_obj = len(batch["object_poses_list"][i])
        for key in LABEL_LIST_KEYS:
            if len(batch[key][i]) != n_obj:
                raise GraspNetInputError(f"scene {i}: {key} has {len(batch[key][i])} objects, "
                                         f"object_poses_list has {n_obj}")
        for o in range(n_obj):
            if tuple(batch["object_poses_list"][i][o].shape) != (3, 4):
                raise GraspNetInputError(f"scene {i} object {o}: pose has shape "
                                         f"{tuple(batch['object_poses_list'][i][o].shape)}, expected (3, 4)")
            npnt = batch["grasp_points_list"][i][o].shape[0]
            want = {"grasp_points_list": (npnt, 3), "grasp_labels_list": (npnt, *grid),
                    "grasp_offsets_list": (npnt, *grid, 3), "grasp_tolerance_list": (npnt, *grid)}
            for key, shape in want.items():
                got = tuple(batch[key][i][o].shape)
                if got != shape:
                    raise GraspNetInputError(f"scene {i} object {o}: {key} has shape {got}, expected {shape}")
