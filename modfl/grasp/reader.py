"""GraspNet-1Billion frame reader: per-frame training samples as the upstream EconomicGrasp loader builds them.

`GraspNetFrames(root, split=..., camera=...)` is a map-style dataset (``len`` / ``[i]``, usable with a torch
DataLoader). It reads a real GraspNet-1B root or a synthetic one written by `modfl.grasp.synth`, and tolerates
roots that hold fewer than 256 frames per scene, a subset of scenes, or one camera only. Anything missing
or malformed raises `modfl.errors.DataError` naming the file; an empty selection is an error, never a
silent empty dataset.

Per-sample dict (N = num_points, n = objects kept in the frame, Np_i = label points of object i, V = 300):

=======================  =====================  =======  ==================================================
key                      shape                  dtype    meaning
=======================  =====================  =======  ==================================================
point_clouds             (N,3)                  float32  camera frame of this frame (after augmentation), m
cloud_colors             (N,3)                  float32  RGB in [0,1]
coordinates_for_voxel    (N,3)                  float32  point_clouds / voxel_size
seg                      (N,)                   int64    label-png value: 0 background/table, obj_id+1
objectness_label         (N,)                   int64    seg > 0
graspness_label          (N,1)                  float32  per-point graspness (min-max normalised per frame)
object_ids               (n,)                   int64    0-based GraspNet object ids, order of the lists
object_poses_list        n x (3,4)              float32  object -> camera (augmentation applied)
grasp_points_list        n x (Np_i,3)           float32  label points in the object frame
grasp_rotations_list     n x (Np_i,V)           int64    best in-plane angle index (0..11), top-view order
grasp_depth_list         n x (Np_i,V)           int64    best depth index (0..3), top-view order
grasp_scores_list        n x (Np_i,V)           float32  score 1.1-mu (0 = no grasp), top-view order
grasp_widths_list        n x (Np_i,V)           float32  width in metres, top-view order
view_graspness_list      n x (Np_i,V)           float32  view graspness, template-view order
top_view_index_list      n x (Np_i,V)           int64    template view ids sorted by view graspness
scene_id, ann_id         int                             GraspNet scene and frame ids
camera                   str                             "kinect" or "realsense"
=======================  =====================  =======  ==================================================

The label keys (graspness_label .. top_view_index_list, object_*) exist only with ``labels=True``.
With ``label_format="graspnet"`` (graspnet-baseline's loader) the economic keys and graspness are replaced by
``grasp_points_list`` n x (Np_i,3), ``grasp_offsets_list`` n x (Np_i,300,12,4,3) (angle, depth, width),
``grasp_labels_list`` n x (Np_i,300,12,4) (μ; ≤ 0 none, 0 where the scene collision label is set) and
``grasp_tolerance_list`` n x (Np_i,300,12,4) (m, 0 where colliding), views in object template order.
"Top-view order" is the order of `top_view_index_list`: column j of the rotation/depth/score/width arrays
is the label for template view ``top_view_index_list[p, j]`` (EconomicGrasp's `generate_economic.py`
layout; the stored uint8 score is s*10 and width is mm, both truncated, and are scaled back here).

Pipeline per frame (graspnet-baseline / EconomicGrasp `get_data_label`):
back-project depth -> mask = depth>0 AND (optionally) the table-frame workspace box of the foreground
widened by 2 cm -> sample `num_points` (without replacement when possible) -> labels at the sampled
points -> (optionally) drop label points farther than 1 cm from every visible point of their object and
objects with fewer than 50 sampled points -> augmentation: x-flip with p=0.5, then a rotation about the
camera x-axis uniform in +-`rotation_deg`, applied to the cloud and the object poses.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from modfl.errors import DataError
from modfl.grasp import layout
from modfl.grasp.fileio import load_mat, load_npy, load_npz, load_png
from modfl.grasp.pointcloud import frame_cloud, sample_indices

NUM_VIEWS = 300
# "economic": EconomicGrasp's per-scene ranked-view labels + graspness; "graspnet": graspnet-baseline's per-object
# dense labels (mu, offsets, tolerance) with the scene collisions applied
LABEL_FORMATS = ("economic", "graspnet")
GRID = (NUM_VIEWS, 12, 4)
ECONOMIC_FIELDS: dict[str, tuple | None] = {
    "points": (None, 3),
    "rotations": (None, NUM_VIEWS),
    "depth": (None, NUM_VIEWS),
    "scores": (None, NUM_VIEWS),
    "widths": (None, NUM_VIEWS),
    "pointid": (None,),
    "vgraspness": (None, NUM_VIEWS),
    "topview": (None, NUM_VIEWS),
}


def list_frames(root: Path, scene_id: int, camera: str) -> list[int]:
    """Frame ids present for one scene and camera (from its depth folder)."""
    depth_dir = layout.camera_dir(root, scene_id, camera) / "depth"
    if not depth_dir.is_dir():
        return []
    ids = []
    for p in depth_dir.glob("*.png"):
        if p.stem.isdigit() and len(p.stem) == 4:
            ids.append(int(p.stem))
    return sorted(ids)


def list_scenes(root: Path) -> list[int]:
    sdir = Path(root) / "scenes"
    if not sdir.is_dir():
        return []
    out = []
    for p in sdir.iterdir():
        name = p.name
        if p.is_dir() and name.startswith("scene_") and name[6:].isdigit():
            out.append(int(name[6:]))
    return sorted(out)


def read_meta(path: Path) -> dict[str, np.ndarray]:
    meta = load_mat(path)
    for key in ("poses", "cls_indexes", "intrinsic_matrix", "factor_depth"):
        if key not in meta:
            raise DataError(f"{path}: meta field {key!r} is missing; regenerate the root or restore the file")
    cls = np.asarray(meta["cls_indexes"]).reshape(-1).astype(np.int64)
    poses = np.asarray(meta["poses"], dtype=np.float32)
    if poses.ndim == 2:  # MATLAB squeezes a single object's (3,4,1) to (3,4)
        poses = poses[:, :, None]
    if poses.shape[:2] != (3, 4) or poses.shape[2] != cls.size:
        raise DataError(f"{path}: poses has shape {poses.shape} but cls_indexes lists {cls.size} objects; expected (3,4,{cls.size})")
    K = np.asarray(meta["intrinsic_matrix"], dtype=np.float64)
    if K.shape != (3, 3):
        raise DataError(f"{path}: intrinsic_matrix has shape {K.shape}, expected (3,3)")
    if cls.size and cls.min() < 1:
        raise DataError(f"{path}: cls_indexes must be 1-based object ids, found {cls.min()}")
    return {"poses": poses, "cls_indexes": cls, "K": K, "factor_depth": float(np.asarray(meta["factor_depth"]).reshape(-1)[0])}


def _wanted_scenes(root: Path, split: str | None, scene_ids: Iterable[int] | None) -> list[int]:
    """The scene ids asked for (all must be present), else the present scenes of `split`."""
    present = set(list_scenes(root))
    if scene_ids is not None:
        wanted = [int(s) for s in scene_ids]
        missing = [s for s in wanted if s not in present]
        if missing:
            raise DataError(f"{root}: scenes {missing} are not in scenes/ (root has {len(present)} scenes)")
    else:
        rng_ids = layout.split_range(split or "train")
        wanted = [s for s in rng_ids if s in present]
        if not wanted:
            raise DataError(f"{root}: no scene of split {split!r} (ids {rng_ids.start}..{rng_ids.stop - 1}) is present")
    return wanted


def _scene_frames(root: Path, scene_ids: list[int], camera: str) -> list[tuple[int, int]]:
    """(scene, frame) of every frame of the scenes for `camera`; a scene without any is an error."""
    frames: list[tuple[int, int]] = []
    for s in scene_ids:
        ids = list_frames(root, s, camera)
        if not ids:
            raise DataError(f"{layout.camera_dir(root, s, camera) / 'depth'}: no frames for camera {camera!r}; "
                            f"this root may hold another camera only")
        frames.extend((s, a) for a in ids)
    return frames


class GraspNetFrames:
    """Map-style dataset of GraspNet-1B frames; see the module docstring for the sample layout."""

    def __init__(
        self,
        root: str | Path,
        split: str | None = "train",
        scene_ids: Iterable[int] | None = None,
        camera: str = layout.DEFAULT_CAMERA,
        num_points: int = 20000,
        augment: bool = False,
        labels: bool = True,
        remove_outlier: bool = True,
        remove_invisible: bool = True,
        rotation_deg: float = 30.0,
        voxel_size: float = 0.005,
        visible_radius: float = 0.01,
        min_object_points: int = 50,
        seed: int = 0,
        cache_scenes: int = 8,
        label_format: str = "economic",
    ) -> None:
        self.root = Path(root)
        if label_format not in LABEL_FORMATS:
            raise DataError(f"unknown label_format {label_format!r}; use one of {', '.join(LABEL_FORMATS)}")
        self.label_format = label_format
        self._objects: OrderedDict[int, dict] = OrderedDict()
        self.camera = layout.check_camera(camera)
        if num_points <= 0:
            raise DataError(f"num_points must be positive, got {num_points}")
        if not (self.root / "scenes").is_dir():
            raise DataError(f"{self.root}: not a GraspNet-1B root (no scenes/ folder); pass the dataset root or run `modfl data synth`")
        self.scene_ids = _wanted_scenes(self.root, split, scene_ids)
        self.num_points = int(num_points)
        self.augment = augment
        self.labels = labels
        self.remove_outlier = remove_outlier
        self.remove_invisible = remove_invisible
        self.rotation_deg = float(rotation_deg)
        self.voxel_size = float(voxel_size)
        self.visible_radius = float(visible_radius)
        self.min_object_points = int(min_object_points)
        self.seed = int(seed)
        self.epoch = 0
        self._cache: OrderedDict[int, dict] = OrderedDict()
        self._cache_size = max(1, int(cache_scenes))

        self.frames: list[tuple[int, int]] = _scene_frames(self.root, self.scene_ids, self.camera)

    # ------------------------------------------------------------ dataset protocol

    def __len__(self) -> int:
        return len(self.frames)

    def set_epoch(self, epoch: int) -> None:
        """Augmentation and sampling are seeded by (seed, epoch, scene id, frame id) so runs are reproducible."""
        self.epoch = int(epoch)

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self.frames):
            raise IndexError(index)
        scene_id, ann_id = self.frames[index]
        # seeded by the frame's identity, not its position: the same frame gets the same cloud whichever scenes the
        # dataset holds (a split's evaluation equals its part of an `all` evaluation)
        rng = np.random.default_rng([self.seed, self.epoch, scene_id, ann_id])
        return self.load_frame(scene_id, ann_id, rng)

    # ------------------------------------------------------------ loading

    def _scene(self, scene_id: int) -> dict:
        if scene_id in self._cache:
            self._cache.move_to_end(scene_id)
            return self._cache[scene_id]
        cam = layout.camera_dir(self.root, scene_id, self.camera)
        info: dict = {}
        if self.remove_outlier:
            info["camera_poses"] = load_npy(cam / "camera_poses.npy", shape=(None, 4, 4))
            info["cam0_wrt_table"] = load_npy(cam / "cam0_wrt_table.npy", shape=(4, 4))
        if self.labels and self.label_format == "graspnet":
            info["object_id_list"] = [int(t) for t in (layout.scene_dir(self.root, scene_id) / "object_id_list.txt")
                                      .read_text().split()]
            info["collision_path"] = layout.collision_label_path(self.root, scene_id)
            info["collision"] = load_npz(info["collision_path"])
        elif self.labels:
            path = layout.economic_label_path(self.root, scene_id)
            if not path.is_file():
                raise DataError(f"{path}: missing; build the training labels with `modfl data labels {self.root}` "
                                f"or read without labels (labels=False)")
            eco = load_npz(path, ECONOMIC_FIELDS)
            n = eco["points"].shape[0]
            for k, v in eco.items():
                if v.shape[0] != n:
                    raise DataError(f"{path}: member {k!r} has {v.shape[0]} rows but points has {n}")
            info["economic"] = {
                "points": eco["points"].astype(np.float32),
                "rotations": eco["rotations"].astype(np.int64),
                "depth": eco["depth"].astype(np.int64),
                "scores": eco["scores"].astype(np.float32) / 10.0,
                "widths": eco["widths"].astype(np.float32) / 1000.0,
                "pointid": eco["pointid"].astype(np.int64),
                "vgraspness": eco["vgraspness"].astype(np.float32),
                "topview": eco["topview"].astype(np.int64),
                "path": path,
            }
        self._cache[scene_id] = info
        while len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return info

    def load_frame(self, scene_id: int, ann_id: int, rng: np.random.Generator | None = None) -> dict:
        rng = rng if rng is not None else np.random.default_rng([self.seed, scene_id, ann_id])
        paths = layout.frame_paths(self.root, scene_id, self.camera, ann_id)
        depth = load_png(paths["depth"], np.uint16)
        if depth.ndim != 2:
            raise DataError(f"{paths['depth']}: depth image has shape {depth.shape}, expected (H,W) uint16")
        seg = load_png(paths["label"], np.uint8, shape=depth.shape)
        rgb = load_png(paths["rgb"], np.uint8, shape=depth.shape + (3,))
        meta = read_meta(paths["meta"])
        scene = self._scene(scene_id)

        cam_to_table = None
        if self.remove_outlier:
            poses = scene["camera_poses"]
            if ann_id >= poses.shape[0]:
                raise DataError(f"{layout.camera_dir(self.root, scene_id, self.camera) / 'camera_poses.npy'}: "
                                f"has {poses.shape[0]} poses but frame {ann_id} exists")
            cam_to_table = scene["cam0_wrt_table"] @ poses[ann_id]
        cloud, mask = frame_cloud(depth, seg, meta["K"], meta["factor_depth"], cam_to_table)
        n_masked = int(mask.sum())
        if n_masked == 0:
            raise DataError(f"{paths['depth']}: no valid point after the depth/workspace mask (empty frame)")
        cloud_m = cloud[mask]
        idx = sample_indices(n_masked, self.num_points, rng)
        pts = cloud_m[idx]
        seg_s = seg[mask][idx].astype(np.int64)
        out = {
            "point_clouds": pts,
            "cloud_colors": rgb[mask][idx].astype(np.float32) / 255.0,
            "seg": seg_s,
            "objectness_label": (seg_s > 0).astype(np.int64),
            "scene_id": scene_id,
            "ann_id": ann_id,
            "camera": self.camera,
        }
        poses_list = [meta["poses"][:, :, i].copy() for i in range(meta["cls_indexes"].size)]
        if self.labels and self.label_format == "graspnet":
            poses_list = self._graspnet_labels(out, meta, scene, poses_list, rng)
        elif self.labels:
            if not paths["graspness"].is_file():
                raise DataError(f"{paths['graspness']}: missing; build the training labels with "
                                f"`modfl data labels {self.root}` or read without labels (labels=False)")
            graspness = load_npy(paths["graspness"])
            if graspness.ndim == 1:
                graspness = graspness[:, None]
            if graspness.shape != (n_masked, 1):
                raise DataError(f"{paths['graspness']}: has shape {graspness.shape} but the masked cloud has {n_masked} points; "
                                f"graspness must be generated with the same depth/workspace mask (remove_outlier={self.remove_outlier})")
            out["graspness_label"] = graspness[idx].astype(np.float32)
            poses_list = self._object_labels(out, meta, scene["economic"], poses_list)
        if self.augment:
            pts, poses_list = self._augment(pts, poses_list, rng)
            out["point_clouds"] = pts
            if self.labels:
                out["object_poses_list"] = poses_list
        out["point_clouds"] = out["point_clouds"].astype(np.float32)
        out["coordinates_for_voxel"] = out["point_clouds"] / np.float32(self.voxel_size)
        return out

    def _object_labels(self, out: dict, meta: dict, eco: dict, poses_list: list[np.ndarray]) -> list[np.ndarray]:
        from scipy.spatial import cKDTree

        cls = meta["cls_indexes"]
        n_obj = cls.size
        if eco["pointid"].size and eco["pointid"].max() >= n_obj:
            raise DataError(f"{eco['path']}: pointid refers to object {int(eco['pointid'].max())} but the frame's meta lists {n_obj}")
        order = np.argsort(eco["pointid"], kind="stable")
        bounds = np.searchsorted(eco["pointid"][order], np.arange(n_obj + 1))
        keys = ("points", "rotations", "depth", "scores", "widths", "vgraspness", "topview")
        names = ("grasp_points_list", "grasp_rotations_list", "grasp_depth_list", "grasp_scores_list",
                 "grasp_widths_list", "view_graspness_list", "top_view_index_list")
        lists: dict[str, list] = {n: [] for n in names}
        kept_ids, kept_poses = [], []
        seg_s, pts = out["seg"], out["point_clouds"]
        for i in range(n_obj):
            rows = order[bounds[i]:bounds[i + 1]]
            pose = poses_list[i]
            if self.remove_invisible:
                visible = pts[seg_s == cls[i]]
                if visible.shape[0] < self.min_object_points:
                    continue
                cam_pts = eco["points"][rows] @ pose[:, :3].T + pose[:, 3]
                dist, _ = cKDTree(visible).query(cam_pts, k=1, distance_upper_bound=self.visible_radius * 1.0001)
                rows = rows[dist <= self.visible_radius]
            kept_ids.append(int(cls[i]) - 1)
            kept_poses.append(pose.astype(np.float32))
            for k, n in zip(keys, names):
                lists[n].append(eco[k][rows])
        out["object_ids"] = np.asarray(kept_ids, dtype=np.int64)
        out["object_poses_list"] = kept_poses
        out.update(lists)
        return kept_poses

    def _object(self, obj_id: int) -> dict:
        """graspnet-baseline's per-object labels (points, offsets, mu, tolerance), kept in a small LRU cache."""
        if obj_id in self._objects:
            self._objects.move_to_end(obj_id)
            return self._objects[obj_id]
        path = layout.object_label_path(self.root, obj_id)
        lab = load_npz(path, {"points": (None, 3), "offsets": (None, *GRID, 3), "scores": (None, *GRID)})
        tpath = layout.tolerance_label_path(self.root, obj_id)
        if not tpath.is_file():
            raise DataError(f"{tpath}: missing; build the tolerance labels with `modfl data labels {self.root}`")
        n = lab["points"].shape[0]
        tol = load_npy(tpath, shape=(n, *GRID))
        if lab["offsets"].shape[0] != n or lab["scores"].shape[0] != n:
            raise DataError(f"{path}: offsets/scores rows differ from the {n} points")
        obj = {"points": lab["points"].astype(np.float32), "offsets": lab["offsets"].astype(np.float32),
               "scores": lab["scores"].astype(np.float32), "tolerance": tol.astype(np.float32)}
        self._objects[obj_id] = obj
        while len(self._objects) > 4 * self._cache_size:
            self._objects.popitem(last=False)
        return obj

    def _graspnet_labels(self, out: dict, meta: dict, scene: dict, poses_list: list[np.ndarray],
                         rng: np.random.Generator) -> list[np.ndarray]:
        """graspnet-baseline `get_data_label`: per kept object its label points, offsets, mu and tolerance, with the
        scene collisions zeroing mu and tolerance, after the visibility filter and a random subset of
        min(max(Np/4, 300), Np) points."""
        from scipy.spatial import cKDTree

        cls = meta["cls_indexes"]
        index_of = {oid: i for i, oid in enumerate(scene["object_id_list"])}
        seg_s, pts = out["seg"], out["point_clouds"]
        lists: dict[str, list] = {k: [] for k in ("grasp_points_list", "grasp_offsets_list", "grasp_labels_list",
                                                 "grasp_tolerance_list")}
        kept_ids, kept_poses = [], []
        for j in range(cls.size):
            oid = int(cls[j]) - 1
            visible = pts[seg_s == cls[j]]
            if visible.shape[0] < self.min_object_points:
                continue
            if oid not in index_of:
                raise DataError(f"{scene['collision_path']}: object {oid} of the frame's meta is not in the scene's "
                                f"object_id_list.txt")
            obj = self._object(oid)
            key = f"arr_{index_of[oid]}"
            collision = scene["collision"].get(key)
            if collision is None or collision.shape != obj["scores"].shape:
                raise DataError(f"{scene['collision_path']}: {key} missing or not shaped like object {oid}'s scores "
                                f"{obj['scores'].shape}")
            pose = poses_list[j]
            rows = np.arange(obj["points"].shape[0])
            if self.remove_invisible:
                cam_pts = obj["points"] @ pose[:, :3].T + pose[:, 3]
                dist, _ = cKDTree(visible).query(cam_pts, k=1, distance_upper_bound=self.visible_radius * 1.0001)
                rows = rows[dist <= self.visible_radius]
            k = min(max(rows.size // 4, 300), rows.size)
            rows = np.sort(rng.choice(rows, size=k, replace=False)) if k < rows.size else rows
            col = collision[rows]
            scores = obj["scores"][rows]
            scores[col] = 0
            tol = obj["tolerance"][rows]
            tol[col] = 0
            kept_ids.append(oid)
            kept_poses.append(pose.astype(np.float32))
            lists["grasp_points_list"].append(obj["points"][rows])
            lists["grasp_offsets_list"].append(obj["offsets"][rows])
            lists["grasp_labels_list"].append(scores)
            lists["grasp_tolerance_list"].append(tol)
        out["object_ids"] = np.asarray(kept_ids, dtype=np.int64)
        out["object_poses_list"] = kept_poses
        out.update(lists)
        return kept_poses

    def _augment(self, pts: np.ndarray, poses: list[np.ndarray], rng: np.random.Generator):
        T = np.eye(3)
        if rng.random() > 0.5:
            T = np.diag([-1.0, 1.0, 1.0]) @ T
        a = np.deg2rad(self.rotation_deg) * (2.0 * rng.random() - 1.0)
        c, s = np.cos(a), np.sin(a)
        T = np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]]) @ T
        pts = (pts @ T.T).astype(np.float32)
        poses = [(T @ p).astype(np.float32) for p in poses]
        return pts, poses

    # ------------------------------------------------------------ convenience

    def frame_ids(self) -> Sequence[tuple[int, int]]:
        return list(self.frames)
