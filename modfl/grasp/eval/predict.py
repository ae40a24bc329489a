"""Run a GPD model over evaluation frames: the one loop shared by the task's `evaluate` and `modfl eval CHECKPOINT`.

A model serves the GPD task when ``model.predict({"point_clouds": (B, N, 3) tensor})`` returns, per cloud,
GraspNet's (M, 17) grasp rows in that frame's camera frame.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np
import torch

from modfl.errors import UserError
from modfl.grasp.geometry import GRASP_ARRAY_WIDTH


def _as_grasp_array(g, where: str) -> np.ndarray:
    arr = g.detach().to("cpu").numpy() if isinstance(g, torch.Tensor) else np.asarray(g)
    if arr.ndim != 2 or arr.shape[1] != GRASP_ARRAY_WIDTH:
        raise UserError(f"{where}: model.predict returned an array of shape {arr.shape}; GPD models return (M, 17) rows")
    return arr.astype(np.float32, copy=False)


def iter_predictions(
    model: torch.nn.Module, frames: Sequence[dict], indices: Iterable[int] | None = None, batch_size: int = 2
) -> Iterator[tuple[int, int, np.ndarray]]:
    """(scene_id, ann_id, (M, 17) float32 grasps) for each frame, predicted ``batch_size`` clouds at a time."""
    idx = list(range(len(frames))) if indices is None else list(indices)
    try:
        device = next(model.parameters()).device
    except StopIteration:
        device = torch.device("cpu")
    for start in range(0, len(idx), batch_size):
        samples = [frames[j] for j in idx[start:start + batch_size]]
        clouds = torch.stack([torch.as_tensor(s["point_clouds"]) for s in samples]).to(device)
        with torch.no_grad():
            grasps = model.predict({"point_clouds": clouds})
        if len(grasps) != len(samples):
            raise UserError(f"model.predict returned {len(grasps)} grasp arrays for a batch of {len(samples)} clouds")
        for s, g in zip(samples, grasps):
            scene_id, ann_id = int(s["scene_id"]), int(s["ann_id"])
            yield scene_id, ann_id, _as_grasp_array(g, f"scene {scene_id} frame {ann_id}")


def dump_path(dump_dir: Path, scene_id: int, camera: str, ann_id: int) -> Path:
    """graspnetAPI's dump layout: ``dump/scene_%04d/<camera>/%04d.npy``."""
    return Path(dump_dir) / f"scene_{scene_id:04d}" / camera / f"{ann_id:04d}.npy"


def save_dump_frame(dump_dir: Path, scene_id: int, camera: str, ann_id: int, grasps: np.ndarray) -> Path:
    path = dump_path(dump_dir, scene_id, camera, ann_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, np.ascontiguousarray(grasps, dtype=np.float32), allow_pickle=False)
    return path
