"""Score a trained model from its run directory: ``modfl eval CHECKPOINT --split ...``.

CHECKPOINT is a run directory (its ``final.safetensors``, else its newest ``checkpoints/round_NNNN``) or
a ``.safetensors`` file inside one. The model, preset and knobs come from the run's ``config.toml``; the
data root from ``--root``, else the run's task config (``data_root``), else its ``data.json`` ("root"
or "data_root": the synthetic benchmark the run trained on). Frames are read without augmentation or
labels, exactly as the GPD task's own evaluation reads them.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Callable

import numpy as np

from modfl.core.checks import describe_path
from modfl.errors import UserError
from modfl.grasp.eval.dump import EvalReport, SceneResult
from modfl.grasp.eval.frame import FrameResult, evaluate_frame
from modfl.grasp.eval.predict import iter_predictions, save_dump_frame
from modfl.grasp import layout
from modfl.grasp.eval.scene import SceneLoader, scenes_in_root

_ROUND_FILE = re.compile(r"^round_(\d+)\.safetensors$")


def resolve_checkpoint(path: Path) -> tuple[Path, Path]:
    """(run directory, weights file) for a run directory or a ``.safetensors`` file inside one."""
    path = Path(path)
    if path.is_dir():
        run_dir = path
        final = run_dir / "final.safetensors"
        if final.is_file():
            return run_dir, final
        rounds = sorted((p for p in (run_dir / "checkpoints").glob("round_*.safetensors") if _ROUND_FILE.match(p.name)),
                        key=lambda p: int(_ROUND_FILE.match(p.name).group(1)))
        if not rounds:
            raise UserError(f"{run_dir}: no final.safetensors and no checkpoints/round_NNNN.safetensors; "
                            "pass a modfl run directory whose training finished at least one round")
        return run_dir, rounds[-1]
    if not path.is_file():
        kind = describe_path(path)
        if kind == "does not exist":
            raise UserError(f"{path}: no such run directory or checkpoint file")
        raise UserError(f"{path}: {kind}; pass a run directory or a checkpoint .safetensors file inside one")
    if path.suffix != ".safetensors" or path.name.endswith(".clients.safetensors"):
        raise UserError(f"{path}: not a model checkpoint; pass a run directory, its final.safetensors or "
                        "checkpoints/round_NNNN.safetensors")
    run_dir = path.parent.parent if path.parent.name == "checkpoints" else path.parent
    return run_dir, path


def run_config(run_dir: Path) -> dict:
    from modfl.core.rundir import load_toml

    cfg_path = Path(run_dir) / "config.toml"
    if not cfg_path.is_file():
        raise UserError(f"{run_dir}: no config.toml; the checkpoint must sit in a modfl run directory")
    cfg = load_toml(cfg_path)
    if not isinstance(cfg.get("model"), dict) or "name" not in cfg["model"]:
        raise UserError(f"{cfg_path}: no [model] table with a name; is this a modfl run's config.toml?")
    return cfg


def data_root_of(run_dir: Path, cfg: dict, override: Path | None) -> Path:
    if override is not None:
        root = Path(override)
        where = "--root"
    else:
        root, where = None, ""
        task = cfg.get("task", {}) if isinstance(cfg.get("task"), dict) else {}
        if task.get("data_root"):
            root, where = Path(task["data_root"]), f"{run_dir}/config.toml [task] data_root"
        else:
            data_json = Path(run_dir) / "data.json"
            if data_json.is_file():
                try:
                    desc = json.loads(data_json.read_text())
                except (OSError, json.JSONDecodeError) as exc:
                    raise UserError(f"{data_json}: unreadable ({exc}); pass --root ROOT") from None
                value = desc.get("root") or desc.get("data_root") if isinstance(desc, dict) else None
                if value:
                    root, where = Path(value), f"{data_json}"
        if root is None:
            raise UserError(f"{run_dir}: the run names no data root (config.toml [task] data_root, data.json); pass --root ROOT")
    if not (root / "scenes").is_dir():
        raise UserError(f"{root} (from {where}): not a GraspNet-format root (no scenes/); pass --root ROOT")
    return root


def load_model(cfg: dict, weights: Path, device: str = "cpu"):
    """Build the run's model from its config and load the checkpoint's tensors (strict)."""
    import torch

    from modfl.core import plugins
    from modfl.core.rundir import load_tensors

    mcfg = cfg["model"]
    if plugins.load("models", mcfg["name"]).task != "gpd":
        raise UserError(f"model {mcfg['name']!r} does not serve the gpd task; only GPD models (task 'gpd') are "
                        "scored by GraspNet AP or predict grasps")
    spec, model = plugins.build_model(mcfg)
    preset = mcfg.get("preset", spec.default_preset)
    state, meta = load_tensors(weights)
    _check_partition(weights, meta, model, spec.name)
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        detail = f"missing {missing[:3]}" if missing else f"unexpected {unexpected[:3]}"
        raise UserError(f"{weights}: tensors do not fit model {spec.name!r} preset {preset!r} ({detail}); "
                        "was the checkpoint written by this run?")
    bad = [k for k in own if tuple(own[k].shape) != tuple(state[k].shape)]
    if bad:
        raise UserError(f"{weights}: tensor {bad[0]} has shape {tuple(state[bad[0]].shape)}, the model expects "
                        f"{tuple(own[bad[0]].shape)} (preset {preset!r}); was the checkpoint written by this run?")
    model.load_state_dict(state)
    try:
        model = model.to(torch.device(device))
    except RuntimeError:
        raise UserError(f"--device {device!r} is not usable here (try cpu)") from None
    model.eval()
    return spec, model, meta


def _check_partition(weights: Path, meta: dict, model, model_name: str) -> None:
    """A checkpoint written by a federation names its model's partition: a file of another model fails here with
    the modules it holds, before any tensor is compared."""
    from modfl.core.partition import ModulePartition
    from modfl.errors import PartitionError

    if "partition" not in meta or not hasattr(model, "partition"):
        return
    try:
        stored = ModulePartition.from_json(meta["partition"])
    except PartitionError as exc:
        raise UserError(f"{weights}: {exc}") from None
    own = model.partition()
    if stored != own:
        raise UserError(f"{weights}: holds modules {', '.join(stored.names)}, but model {model_name!r} has "
                        f"{', '.join(own.names)}; the checkpoint belongs to another model")


def model_num_points(cfg: dict, spec, model) -> int:
    """Points per cloud the run's model was trained on: the task's setting, else the model's hint, else 20000."""
    task = cfg.get("task", {}) if isinstance(cfg.get("task"), dict) else {}
    num_points = int(task.get("num_points") or 0)
    if not num_points and spec.task_hints is not None:
        num_points = int(spec.task_hints(model).get("num_points", 0) or 0)
    return num_points or int(getattr(model, "num_points", 20000))


def evaluate_checkpoint(
    checkpoint: Path,
    split: str = "all",
    root: Path | None = None,
    top_k: int = 50,
    save_dump: Path | None = None,
    camera: str | None = None,
    table: str = "points",
    contacts: str = "sdf",
    batch_size: int = 2,
    device: str = "cpu",
    max_frames: int = 0,
    on_frame: Callable[[int, int, FrameResult], None] | None = None,
) -> EvalReport:
    """Predict on every frame of the split's scenes in the root and score them (graspnetAPI's AP)."""
    from modfl.grasp.reader import GraspNetFrames

    _check_options(top_k, batch_size, max_frames, device)
    run_dir, weights = resolve_checkpoint(checkpoint)
    cfg = run_config(run_dir)
    data_root = data_root_of(run_dir, cfg, root)
    task = cfg.get("task", {}) if isinstance(cfg.get("task"), dict) else {}
    camera = camera or task.get("camera") or layout.DEFAULT_CAMERA
    spec, model, meta = load_model(cfg, weights, device)
    num_points = model_num_points(cfg, spec, model)

    scene_ids = scenes_in_root(data_root, split)
    if not scene_ids:
        raise UserError(f"{data_root}: holds no test scene of split {split!r} ({layout.eval_split_ranges_text()})")
    frames = GraspNetFrames(data_root, scene_ids=scene_ids, camera=camera, num_points=num_points,
                            augment=False, labels=False, seed=0)
    n = len(frames)
    indices = range(min(n, max_frames) if max_frames else n)
    scenes = _score_frames(model, frames, indices, batch_size, SceneLoader(data_root, camera), camera, top_k, table,
                           contacts, save_dump, on_frame)
    info = {
        "checkpoint": str(weights),
        "run_dir": str(run_dir),
        "round": meta.get("round"),
        "model": spec.name,
        "preset": cfg["model"].get("preset", spec.default_preset),
        "root": str(data_root),
        "num_points": num_points,
    }
    if save_dump is not None:
        info["dump"] = str(save_dump)
    return EvalReport(camera=camera, split=split, top_k=top_k, table=table, scenes=scenes, contacts=contacts, info=info)


def _check_options(top_k: int, batch_size: int, max_frames: int, device: str) -> None:
    if top_k < 1:
        raise UserError(f"--top-k is {top_k}; it must be ≥ 1 (GraspNet uses 50, the paper also reports 10)")
    if batch_size < 1:
        raise UserError(f"--batch-size is {batch_size}; it must be ≥ 1")
    if max_frames < 0:
        raise UserError(f"--max-frames is {max_frames}; it must be ≥ 0 (0: every frame of the split)")
    from modfl.core.checks import check_device
    check_device(device)


def _score_frames(model, frames, indices, batch_size: int, loader: SceneLoader, camera: str, top_k: int, table: str,
                  contacts: str, save_dump: Path | None,
                  on_frame: Callable[[int, int, FrameResult], None] | None) -> list[SceneResult]:
    """Predict on the frames `indices` and score each; the results gathered per scene, in scene order."""
    per_scene: dict[int, dict] = {}
    for scene_id, ann_id, grasps in iter_predictions(model, frames, indices, batch_size):
        if save_dump is not None:
            save_dump_frame(save_dump, scene_id, camera, ann_id, grasps)
        res = evaluate_frame(grasps, loader.frame(scene_id, ann_id), top_k, table=table, contacts=contacts,
                             source=f"scene {scene_id} frame {ann_id}")
        acc = per_scene.setdefault(scene_id, {"frames": [], "precision": [], "counts": {}})
        acc["frames"].append(ann_id)
        acc["precision"].append(res.precision)
        for k, v in res.counts.items():
            acc["counts"][k] = acc["counts"].get(k, 0) + v
        if on_frame is not None:
            on_frame(scene_id, ann_id, res)
    return [SceneResult(s, layout.eval_split_of(s), a["frames"], np.stack(a["precision"]), a["counts"])
            for s, a in sorted(per_scene.items())]
