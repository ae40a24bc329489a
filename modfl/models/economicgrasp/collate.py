"""Batching and validation of EconomicGrasp inputs.

Per-sample dict expected from the GPD task / GraspNet reader (numpy arrays or torch tensors; the keys and meanings of
upstream EconomicGrasp's `GraspNetDataset.get_data_label`). N is the number of sampled points of the scene (the
model's `num_points`; all samples in a batch must share N), n_obj the number of labelled objects, Np_i the label points
of object i, K the ranked views per label point (300 in the released labels: every view, best first) and V = 300.

| key                    | type / shape                | dtype           | meaning                                            |
|------------------------|-----------------------------|-----------------|----------------------------------------------------|
| `point_clouds`         | (N, 3)                      | float32         | points in metres, camera frame                     |
| `objectness_label`     | (N,) (or (N, 1))            | integer / bool  | 1 on object points (seg > 0), else 0               |
| `graspness_label`      | (N,) (or (N, 1))            | float32         | per-point graspness in [0, 1]                      |
| `object_poses_list`    | list of n_obj (3, 4)        | float32         | object -> camera [R | t]                           |
| `grasp_points_list`    | list of (Np_i, 3)           | float32         | label points, object frame                         |
| `grasp_rotations_list` | list of (Np_i, K)           | integer         | angle class 0..11 of the best grasp, per ranked view |
| `grasp_depth_list`     | list of (Np_i, K)           | integer         | depth class 0..3 (depth = (d+1) cm)                |
| `grasp_scores_list`    | list of (Np_i, K)           | float32         | s = 1.1 - mu in 0.1 steps (uint8 / 10), 0 = none   |
| `grasp_widths_list`    | list of (Np_i, K)           | float32         | width in metres (uint8 / 1000)                     |
| `view_graspness_list`  | list of (Np_i, V)           | float32         | view graspness, column = object-frame view id      |
| `top_view_index_list`  | list of (Np_i, K)           | integer         | object-frame view ids, best first; column k of the four grasp fields above belongs to view top_view_index[p, k] |

Only `point_clouds` is needed for prediction; training needs all keys. Extra keys are carried along: arrays of equal
shape are stacked, others (e.g. per-scene object ids) and non-arrays stay per-scene lists.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

from modfl.errors import UserError
from modfl.models.batching import collate_samples

LABEL_LIST_KEYS = ("object_poses_list", "grasp_points_list", "grasp_rotations_list", "grasp_depth_list",
                   "grasp_scores_list", "grasp_widths_list", "view_graspness_list", "top_view_index_list")
POINT_LABEL_KEYS = ("objectness_label", "graspness_label")
TRAIN_KEYS = ("point_clouds",) + POINT_LABEL_KEYS + LABEL_LIST_KEYS
POINT_KEYS = ("point_clouds",) + POINT_LABEL_KEYS


class EconomicGraspInputError(UserError):
    """An EconomicGrasp batch is missing a key or holds a wrongly shaped / non-finite array."""


def _tensor(x: Any, what: str) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x
    if isinstance(x, np.ndarray):
        if x.dtype == object:
            raise EconomicGraspInputError(f"{what} is an object array; give a numeric array")
        return torch.from_numpy(np.ascontiguousarray(x))
    raise EconomicGraspInputError(f"{what} must be a numpy array or torch tensor, got {type(x).__name__}")


def collate(samples: Sequence[dict]) -> dict:
    """Stack per-sample dicts into a batch: point arrays become (B, N, ...) tensors, label lists stay per scene."""
    return collate_samples(samples, label_list_keys=LABEL_LIST_KEYS, point_keys=POINT_KEYS, tensor=_tensor,
                           error=EconomicGraspInputError, shape_mismatch=_shape_mismatch)


def _shape_mismatch(key: str, shapes: set) -> str:
    return (f"samples disagree on the shape of {key!r}: {sorted(shapes)}; sample every scene to the same "
            f"number of points (the model's num_points)")


def check_points(batch: dict) -> torch.Tensor:
    """The (B, N, 3) float cloud of a batch, or a one-line error saying what is wrong with it."""
    if "point_clouds" not in batch:
        raise EconomicGraspInputError("batch has no 'point_clouds'; give a (B, N, 3) float tensor (see collate.py)")
    pc = _tensor(batch["point_clouds"], "point_clouds")
    if pc.ndim == 2 and pc.shape[-1] == 3:
        pc = pc.unsqueeze(0)
    if pc.ndim != 3 or pc.shape[-1] != 3:
        raise EconomicGraspInputError(f"point_clouds has shape {tuple(pc.shape)}, expected (B, N, 3)")
    if pc.shape[0] == 0 or pc.shape[1] == 0:
        raise EconomicGraspInputError(
            f"point_clouds is empty (shape {tuple(pc.shape)}); every scene needs at least one point -- check the depth "
            f"image and workspace mask of the sample")
    if not pc.is_floating_point():
        raise EconomicGraspInputError(f"point_clouds has dtype {pc.dtype}, expected a float type")
    bad = ~torch.isfinite(pc).all(dim=-1)
    if bool(bad.any()):
        counts = bad.sum(dim=1).tolist()
        which = ", ".join(f"scene {i}: {c}" for i, c in enumerate(counts) if c)
        raise EconomicGraspInputError(
            f"point_clouds holds non-finite (NaN/inf) points ({which}); drop invalid depth pixels before sampling")
    return pc


def check_labels(batch: dict, num_points: int, num_view: int) -> None:
    missing = [k for k in TRAIN_KEYS if k not in batch]
    if missing:
        raise EconomicGraspInputError(f"training batch lacks {', '.join(missing)}; see modfl/models/economicgrasp/collate.py")
    b = len(batch["point_clouds"])
    for key in POINT_LABEL_KEYS:
        t = _tensor(batch[key], key)
        if t.shape[:2] != (b, num_points) or (t.ndim == 3 and t.shape[2] != 1) or t.ndim > 3:
            raise EconomicGraspInputError(f"{key} has shape {tuple(t.shape)}, expected ({b}, {num_points})")
    for key in LABEL_LIST_KEYS:
        if len(batch[key]) != b:
            raise EconomicGraspInputError(f"{key} has {len(batch[key])} scenes, the cloud has {b}")
    for i in range(b):
        n_obj = len(batch["object_poses_list"][i])
        for key in LABEL_LIST_KEYS:
            if len(batch[key][i]) != n_obj:
                raise EconomicGraspInputError(
                    f"scene {i}: {key} has {len(batch[key][i])} objects but object_poses_list has {n_obj}")
        for o in range(n_obj):
            pose = batch["object_poses_list"][i][o]
            if tuple(pose.shape) != (3, 4):
                raise EconomicGraspInputError(f"scene {i} object {o}: pose has shape {tuple(pose.shape)}, expected (3, 4)")
            npnt = batch["grasp_points_list"][i][o].shape[0]
            if tuple(batch["grasp_points_list"][i][o].shape) != (npnt, 3):
                raise EconomicGraspInputError(
                    f"scene {i} object {o}: grasp_points has shape {tuple(batch['grasp_points_list'][i][o].shape)}, "
                    f"expected (Np, 3)")
            k = batch["top_view_index_list"][i][o].shape[-1] if batch["top_view_index_list"][i][o].ndim == 2 else -1
            for key in ("grasp_rotations_list", "grasp_depth_list", "grasp_scores_list", "grasp_widths_list",
                        "top_view_index_list"):
                shape = tuple(batch[key][i][o].shape)
                if shape != (npnt, k):
                    raise EconomicGraspInputError(
                        f"scene {i} object {o}: {key} has shape {shape}, expected ({npnt}, K) matching "
                        f"top_view_index ({npnt}, {k})")
            shape = tuple(batch["view_graspness_list"][i][o].shape)
            if shape != (npnt, num_view):
                raise EconomicGraspInputError(
                    f"scene {i} object {o}: view_graspness has shape {shape}, expected ({npnt}, {num_view})")
