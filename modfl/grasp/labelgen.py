"""Derive the training labels the reader needs from a root's object and collision labels.

A real GraspNet-1B download ships `grasp_label/` and `collision_label/` but not EconomicGrasp's
`economic_grasp_label_300views/` nor GSNet's `graspness/`; upstream builds them with
`generate_economic.py` and `generate_graspness.py`. `build_training_labels` does the same with this
package's code (same rules, see `modfl.grasp.economic`), per scene, and skips files that already exist.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from modfl.errors import DataError
from modfl.grasp import layout
from modfl.grasp.economic import economic_labels, frame_graspness, object_point_graspness
from modfl.grasp.fileio import load_npy, load_npz, load_png, save_npy, save_npz
from modfl.grasp.pointcloud import frame_cloud
from modfl.grasp.reader import list_frames, list_scenes, read_meta


def build_training_labels(root: str | Path, camera: str = layout.DEFAULT_CAMERA, scene_ids: Iterable[int] | None = None,
                          overwrite: bool = False, remove_outlier: bool = True,
                          on_scene: Callable[[int], None] | None = None) -> int:
    """Write missing economic labels (per scene), graspness (per frame) and graspnet-baseline tolerance labels (per
    object of those scenes); returns the number of files written."""
    root = Path(root)
    layout.check_camera(camera)
    ids = list_scenes(root) if scene_ids is None else [int(s) for s in scene_ids]
    if not ids:
        raise DataError(f"{root}: no scenes to label")
    written = build_tolerance_labels(root, ids, overwrite)
    for s in ids:
        obj_ids = [int(t) for t in (layout.scene_dir(root, s) / "object_id_list.txt").read_text().split()]
        frames = list_frames(root, s, camera)
        eco_path = layout.economic_label_path(root, s)
        g_paths = [layout.frame_paths(root, s, camera, a)["graspness"] for a in frames]
        need_eco = overwrite or not eco_path.is_file()
        need_g = [overwrite or not p.is_file() for p in g_paths]
        if not need_eco and not any(need_g):
            continue
        labels, collisions = _scene_labels(root, s, obj_ids)
        if need_eco:
            eco = economic_labels([l["points"] for l in labels], [l["scores"] for l in labels],
                                  [l["offsets"][..., 2] for l in labels], collisions)
            save_npz(eco_path, eco)
            written += 1
        if any(need_g):
            point_g = [object_point_graspness(l["scores"], c) for l, c in zip(labels, collisions)]
            cdir = layout.camera_dir(root, s, camera)
            poses_all = load_npy(cdir / "camera_poses.npy", (None, 4, 4)) if remove_outlier else None
            cam0 = load_npy(cdir / "cam0_wrt_table.npy", (4, 4)) if remove_outlier else None
            for ann, path, need in zip(frames, g_paths, need_g):
                if need:
                    fp = layout.frame_paths(root, s, camera, ann)
                    g = _frame_graspness(fp, obj_ids, labels, point_g, cam0, poses_all, ann)
                    save_npy(path, g.astype(np.float16))
                    written += 1
        if on_scene is not None:
            on_scene(s)
    return written


def _scene_labels(root: Path, s: int, obj_ids: list[int]) -> tuple[list[dict], list[np.ndarray]]:
    """The object labels of scene s's objects and their collision masks (checked to match)."""
    col = load_npz(layout.collision_label_path(root, s))
    labels, collisions = [], []
    for i, oid in enumerate(obj_ids):
        lab = load_npz(layout.object_label_path(root, oid), {"points": (None, 3), "offsets": (None, None, None, None, 3),
                                                            "scores": (None, None, None, None)})
        key = f"arr_{i}"
        if key not in col or col[key].shape != lab["scores"].shape:
            raise DataError(f"{layout.collision_label_path(root, s)}: {key} missing or not shaped like "
                            f"{layout.object_label_path(root, oid)} scores {lab['scores'].shape}")
        labels.append(lab)
        collisions.append(col[key])
    return labels, collisions


def _frame_graspness(fp: dict, obj_ids: list[int], labels: list[dict], point_g: list[np.ndarray],
                     cam0: np.ndarray | None, poses_all: np.ndarray | None, ann: int) -> np.ndarray:
    """Graspness of frame `ann`'s cloud points under the reader's mask (`cam0` None: no outlier removal)."""
    depth = load_png(fp["depth"], np.uint16)
    seg = load_png(fp["label"], np.uint8, shape=depth.shape)
    meta = read_meta(fp["meta"])
    cloud, mask = frame_cloud(depth, seg, meta["K"], meta["factor_depth"],
                              cam0 @ poses_all[ann] if cam0 is not None else None)
    # label points of every object, posed in this frame's camera by the meta poses (1-based cls ids)
    order = {oid + 1: i for i, oid in enumerate(obj_ids)}
    pts, vals = [], []
    for j, cls in enumerate(meta["cls_indexes"]):
        i = order.get(int(cls))
        if i is None:
            raise DataError(f"{fp['meta']}: object {int(cls) - 1} is not in object_id_list.txt")
        P = meta["poses"][:, :, j].astype(np.float64)
        pts.append(labels[i]["points"] @ P[:, :3].T + P[:, 3])
        vals.append(point_g[i])
    return frame_graspness(cloud[mask], np.concatenate(pts), np.concatenate(vals))


def build_tolerance_labels(root: str | Path, scene_ids: Iterable[int], overwrite: bool = False) -> int:
    """Write `tolerance/%03d_tolerance.npy` for every object of the scenes that lacks it; returns the files written."""
    from modfl.grasp.tolerance import object_tolerance

    root = Path(root)
    objs: set[int] = set()
    for s in scene_ids:
        objs.update(int(t) for t in (layout.scene_dir(root, s) / "object_id_list.txt").read_text().split())
    written = 0
    for oid in sorted(objs):
        path = layout.tolerance_label_path(root, oid)
        if path.is_file() and not overwrite:
            continue
        lab = load_npz(layout.object_label_path(root, oid), {"points": (None, 3), "scores": (None, None, None, None)})
        save_npy(path, object_tolerance(lab["points"], lab["scores"]))
        written += 1
    return written
