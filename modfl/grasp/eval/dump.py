"""Score grasps saved in graspnetAPI's dump layout (``dump/scene_%04d/<camera>/%04d.npy``) against a root.

Each scene of the requested split that the root holds is scored on every annotated frame it has
(real roots: 256 per camera; synthetic ones fewer). A group's AP is the mean over all its frames
(graspnetAPI: mean(res[...]) over scenes × frames), AP_0.8 and AP_0.4 slice the μ axis.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from modfl.core.checks import not_a_folder
from modfl.errors import DataError
from modfl.grasp.eval.frame import FrameResult, evaluate_frame
from modfl.grasp import layout
from modfl.grasp.eval.scene import SceneLoader, scenes_in_root
from modfl.grasp.forceclosure import FRICTION_COEFS
from modfl.grasp.geometry import GRASP_ARRAY_WIDTH


@dataclass
class SceneResult:
    scene_id: int
    split: str | None
    frame_ids: list[int]
    precision: np.ndarray  # (frames, top_k, 6)
    counts: dict[str, int] = field(default_factory=dict)

    def summary(self) -> dict:
        return {"scene_id": self.scene_id, "split": self.split, "frames": len(self.frame_ids), **ap_summary(self.precision), "counts": self.counts}


def ap_summary(precision: np.ndarray) -> dict:
    """AP, AP_0.8, AP_0.4 and AP per μ (percent) of a (..., top_k, 6) precision stack."""
    if precision.size == 0:
        return {"ap": None, "ap_0.8": None, "ap_0.4": None, "ap_mu": None}
    per_mu = 100.0 * precision.reshape(-1, precision.shape[-1]).mean(axis=0)
    mu = list(FRICTION_COEFS)
    return {
        "ap": float(per_mu.mean()),
        "ap_0.8": float(per_mu[mu.index(0.8)]),
        "ap_0.4": float(per_mu[mu.index(0.4)]),
        "ap_mu": {f"{m:.1f}": float(v) for m, v in zip(mu, per_mu)},
    }


@dataclass
class EvalReport:
    camera: str
    split: str
    top_k: int
    table: str
    scenes: list[SceneResult]
    contacts: str = "sdf"
    info: dict = field(default_factory=dict)  # where the grasps came from (dump folder, checkpoint, ...)

    def group(self, name: str) -> list[SceneResult]:
        return self.scenes if name == "overall" else [s for s in self.scenes if s.split == name]

    def group_summary(self, name: str) -> dict:
        members = self.group(name)
        stack = np.concatenate([s.precision for s in members]) if members else np.zeros((0, self.top_k, 6))
        return {"scenes": len(members), "frames": int(stack.shape[0]), **ap_summary(stack)}

    def to_dict(self) -> dict:
        return {
            "metric": "graspnet_ap",
            "units": "percent",
            "camera": self.camera,
            "split": self.split,
            "top_k": self.top_k,
            "table": self.table,
            "contacts": self.contacts,
            "friction_coefs": [float(c) for c in FRICTION_COEFS],
            "groups": {g: self.group_summary(g) for g in (*layout.EVAL_SPLITS, "overall")},
            "scenes_scored": len(self.scenes),
            "frames_scored": int(sum(len(s.frame_ids) for s in self.scenes)),
            **self.info,
            "scenes": [s.summary() for s in self.scenes],
        }


def load_dump_frame(path: Path) -> np.ndarray:
    """One dump file as an (N, 17) array (shape checks are left to the evaluator's validation)."""
    if not path.is_file():
        raise DataError(
            f"{path}: dump missing; write one (N, {GRASP_ARRAY_WIDTH}) .npy per annotated frame "
            f"(an empty (0, {GRASP_ARRAY_WIDTH}) array when a frame has no grasps)"
        )
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise DataError(f"{path}: not a plain numeric .npy ({exc}); save grasps with np.save of a float array") from None
    if arr.ndim == 2 and arr.shape[0] == 0:
        return np.zeros((0, GRASP_ARRAY_WIDTH))
    return arr


def evaluate_scene(
    loader: SceneLoader,
    dump_dir: Path,
    scene_id: int,
    top_k: int = 50,
    table: str = "points",
    on_frame: Callable[[int, int, FrameResult], None] | None = None,
    contacts: str = "sdf",
) -> SceneResult:
    precision, counts, frames = [], {}, loader.frame_ids(scene_id)
    for ann_id in frames:
        path = Path(dump_dir) / f"scene_{scene_id:04d}" / loader.camera / f"{ann_id:04d}.npy"
        res = evaluate_frame(
            load_dump_frame(path), loader.frame(scene_id, ann_id), top_k, table=table, contacts=contacts, source=str(path)
        )
        precision.append(res.precision)
        for k, v in res.counts.items():
            counts[k] = counts.get(k, 0) + v
        if on_frame is not None:
            on_frame(scene_id, ann_id, res)
    return SceneResult(scene_id, layout.eval_split_of(scene_id), frames, np.stack(precision), counts)


def evaluate_dump(
    dump_dir: Path,
    root: Path,
    split: str = "all",
    camera: str = layout.DEFAULT_CAMERA,
    top_k: int = 50,
    table: str = "points",
    on_frame: Callable[[int, int, FrameResult], None] | None = None,
    contacts: str = "sdf",
) -> EvalReport:
    """Score a graspnetAPI-style dump for the scenes of ``split`` present under ``root``."""
    dump_dir, root = Path(dump_dir), Path(root)
    if not dump_dir.is_dir():
        why = not_a_folder(dump_dir)
        raise DataError(f"{dump_dir}: {'dump folder not found' if why == 'does not exist' else why}; expected "
                        f"dump/scene_%04d/{camera}/%04d.npy files")
    if not root.is_dir():
        raise DataError(f"{root}: {not_a_folder(root)}; pass a GraspNet-format root (--root)")
    if not (root / "scenes").is_dir():
        raise DataError(f"{root}: no scenes/ folder; pass a GraspNet-format root (--root)")
    scene_ids = scenes_in_root(root, split)
    if not scene_ids:
        raise DataError(f"{root}: holds no test scene of split {split!r} "
                        f"(scene ids: {layout.eval_split_ranges_text()})")
    loader = SceneLoader(root, camera)
    scenes = [evaluate_scene(loader, dump_dir, s, top_k, table, on_frame, contacts) for s in scene_ids]
    return EvalReport(camera=camera, split=split, top_k=top_k, table=table, scenes=scenes, contacts=contacts,
                      info={"dump": str(dump_dir), "root": str(root)})
