"""`check_root(root)`: validate a GraspNet-1B root and say exactly which file is missing or malformed.

Every frame's files are checked for existence; image, meta and array contents are checked for the first
and last frame of every scene and camera (all frames with ``deep=True``). Large label archives are checked
from their .npy headers only (shape, dtype and zip integrity), which also catches truncated files.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from modfl.core.checks import not_a_folder
from modfl.errors import DataError
from modfl.grasp import layout
from modfl.grasp.reader import ECONOMIC_FIELDS, list_frames, list_scenes, read_meta


@dataclass
class RootReport:
    root: Path
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    scenes: list[int] = field(default_factory=list)
    frames: dict[str, int] = field(default_factory=dict)  # camera -> frame count
    objects: set[int] = field(default_factory=set)

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        cams = ", ".join(f"{c}: {n} frames" for c, n in sorted(self.frames.items())) or "no frames"
        return f"{self.root}: {len(self.scenes)} scenes, {len(self.objects)} objects, {cams}"

    def raise_if_bad(self) -> None:
        if self.problems:
            more = f" (+{len(self.problems) - 1} more; run `modfl data check {self.root}`)" if len(self.problems) > 1 else ""
            raise DataError(self.problems[0] + more)


def npz_headers(path: Path) -> dict[str, tuple[tuple, np.dtype]]:
    """Shapes and dtypes of an .npz's members from their headers, without reading the data."""
    out = {}
    with zipfile.ZipFile(path) as zf:
        bad = zf.testzip() if path.stat().st_size < 50e6 else None
        if bad is not None:
            raise zipfile.BadZipFile(f"member {bad} fails its CRC check")
        for name in zf.namelist():
            with zf.open(name) as f:
                version = np.lib.format.read_magic(f)
                reader = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                shape, _, dtype = reader(f)
            out[name[:-4] if name.endswith(".npy") else name] = (shape, dtype)
    return out


def _shape_ok(shape: tuple, pattern: tuple) -> bool:
    return len(shape) == len(pattern) and all(p is None or s == p for s, p in zip(shape, pattern))


def check_root(root: str | Path, deep: bool = False, cameras: tuple[str, ...] | None = None) -> RootReport:
    root = Path(root)
    rep = RootReport(root)
    P = rep.problems.append
    if not root.is_dir():
        P(f"{root}: {not_a_folder(root)}")
        return rep
    if not (root / "scenes").is_dir():
        P(f"{root / 'scenes'}: missing; a GraspNet-1B root holds scenes/, models/, grasp_label/, collision_label/")
        return rep
    rep.scenes = list_scenes(root)
    if not rep.scenes:
        P(f"{root / 'scenes'}: holds no scene_%04d folder")
    label_np: dict[int, int] = {}
    for s in rep.scenes:
        sdir = layout.scene_dir(root, s)
        ids = _object_ids(sdir / "object_id_list.txt", P)
        rep.objects.update(ids)
        cams_here = [c.name for c in sdir.iterdir() if c.is_dir()]
        for c in cams_here:
            if c not in layout.CAMERAS:
                P(f"{sdir / c}: unknown camera folder {c!r}; GraspNet-1B cameras are {' and '.join(layout.CAMERAS)}")
        use = [c for c in layout.CAMERAS if c in cams_here and (cameras is None or c in cameras)]
        if not use:
            P(f"{sdir}: no camera folder ({' or '.join(cameras or layout.CAMERAS)})")
        for cam in use:
            _check_camera(root, s, cam, ids, deep, rep)
        for oid in ids:
            if oid not in label_np:
                label_np[oid] = _check_object(root, oid, rep)
        _check_collision(root, s, ids, label_np, rep)
        _check_economic(root, s, len(ids), rep)
    return rep


def _object_ids(path: Path, P) -> list[int]:
    if not path.is_file():
        P(f"{path}: missing (one 0-based object id per line)")
        return []
    try:
        ids = [int(t) for t in path.read_text().split()]
    except ValueError:
        P(f"{path}: not a list of integer object ids")
        return []
    if not ids:
        P(f"{path}: empty; a scene needs at least one object")
    if len(set(ids)) != len(ids):
        P(f"{path}: lists an object twice")
    return ids


def _check_camera(root: Path, s: int, cam: str, ids: list[int], deep: bool, rep: RootReport) -> None:
    P = rep.problems.append
    cdir = layout.camera_dir(root, s, cam)
    frames = list_frames(root, s, cam)
    rep.frames[cam] = rep.frames.get(cam, 0) + len(frames)
    if not frames:
        P(f"{cdir / 'depth'}: no %04d.png frames")
        return
    arrays = {"camK.npy": (3, 3), "camera_poses.npy": (None, 4, 4), "cam0_wrt_table.npy": (4, 4)}
    for name, shape in arrays.items():
        path = cdir / name
        if not path.is_file():
            P(f"{path}: missing")
            continue
        try:
            arr = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            P(f"{path}: unreadable ({exc})")
            continue
        if not _shape_ok(arr.shape, shape):
            P(f"{path}: shape {arr.shape}, expected {shape}")
        elif name == "camera_poses.npy" and arr.shape[0] <= max(frames):
            P(f"{path}: {arr.shape[0]} poses but frame {max(frames):04d} exists")
    has_graspness = (root / "graspness").is_dir()
    for ann in frames:
        paths = layout.frame_paths(root, s, cam, ann)
        for key in ("rgb", "label", "meta", "annotation"):
            if not paths[key].is_file():
                P(f"{paths[key]}: missing")
        if has_graspness and not paths["graspness"].is_file():
            P(f"{paths['graspness']}: missing")
    for ann in (frames if deep else sorted({frames[0], frames[-1]})):
        _check_frame(root, s, cam, ann, ids, rep)
    if not has_graspness:
        rep.warnings.append(f"{root / 'graspness'}: missing; needed for training labels (GSNet generate_graspness)")


def _check_frame(root: Path, s: int, cam: str, ann: int, ids: list[int], rep: RootReport) -> None:
    from modfl.grasp.fileio import load_png

    P = rep.problems.append
    paths = layout.frame_paths(root, s, cam, ann)
    try:
        depth = load_png(paths["depth"], np.uint16)
        if depth.ndim != 2:
            raise DataError(f"{paths['depth']}: depth has shape {depth.shape}, expected (H,W)")
        if paths["label"].is_file():
            load_png(paths["label"], np.uint8, shape=depth.shape)
        if paths["rgb"].is_file():
            load_png(paths["rgb"], np.uint8, shape=depth.shape + (3,))
        if paths["meta"].is_file():
            meta = read_meta(paths["meta"])
            extra = sorted(set((meta["cls_indexes"] - 1).tolist()) - set(ids))
            if extra:
                P(f"{paths['meta']}: cls_indexes name objects {extra} that object_id_list.txt does not list")
        if paths["graspness"].is_file():
            g = np.load(paths["graspness"], allow_pickle=False, mmap_mode="r")
            if g.ndim not in (1, 2) or (g.ndim == 2 and g.shape[1] != 1):
                P(f"{paths['graspness']}: shape {g.shape}, expected (N_masked,1)")
            elif paths["label"].is_file() and paths["meta"].is_file():
                counts = _masked_counts(root, s, cam, ann, depth, paths)
                if counts and g.shape[0] not in counts:
                    P(f"{paths['graspness']}: {g.shape[0]} rows, but the frame's masked cloud has "
                      f"{' or '.join(str(c) for c in sorted(set(counts)))} points (workspace mask / depth > 0); "
                      "regenerate it with `modfl data labels`")
    except DataError as exc:
        P(str(exc))
    except (ValueError, OSError) as exc:
        P(f"{paths['graspness']}: unreadable ({exc})")


def _masked_counts(root: Path, s: int, cam: str, ann: int, depth: np.ndarray, paths: dict) -> list[int]:
    """Point counts a graspness file may have: the reader's workspace-masked cloud, or all valid depth (no outlier
    removal); empty when the camera poses needed for the workspace mask are unreadable (reported elsewhere)."""
    from modfl.grasp.fileio import load_png
    from modfl.grasp.pointcloud import frame_cloud

    meta = read_meta(paths["meta"])
    seg = load_png(paths["label"], np.uint8, shape=depth.shape)
    cdir = layout.camera_dir(root, s, cam)
    try:
        poses = np.load(cdir / "camera_poses.npy", allow_pickle=False)
        table = np.load(cdir / "cam0_wrt_table.npy", allow_pickle=False)
        cam_to_table = table @ poses[ann]
    except (OSError, ValueError, IndexError):
        return []
    _, in_workspace = frame_cloud(depth, seg, meta["K"], meta["factor_depth"], cam_to_table)
    return [int(in_workspace.sum()), int((depth > 0).sum())]


def _check_object(root: Path, oid: int, rep: RootReport) -> int:
    P = rep.problems.append
    mdir = layout.model_dir(root, oid)
    if not (mdir / "nontextured.ply").is_file():
        P(f"{mdir / 'nontextured.ply'}: missing (object model points)")
    if not (mdir / "textured.sdf").is_file() and not (root / "dex_models" / f"{oid:03d}.pkl").is_file():
        rep.warnings.append(f"{mdir / 'textured.sdf'}: missing; graspnetAPI's evaluator needs it (or dex_models/)")
    path = layout.object_label_path(root, oid)
    if not path.is_file():
        P(f"{path}: missing (object grasp labels)")
        return -1
    try:
        h = npz_headers(path)
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        P(f"{path}: unreadable, truncated or corrupt ({exc})")
        return -1
    want = {"points": (None, 3), "offsets": (None, 300, 12, 4, 3), "collision": (None, 300, 12, 4), "scores": (None, 300, 12, 4)}
    n = h.get("points", ((-1,), None))[0][0]
    for k, shape in want.items():
        if k not in h:
            P(f"{path}: member {k!r} missing")
        elif not _shape_ok(h[k][0], shape) or h[k][0][0] != n:
            P(f"{path}: member {k!r} has shape {h[k][0]}, expected ({n},{','.join(str(x) for x in shape[1:])})")
    _check_tolerance(root, oid, n, rep)
    return n


def npy_header(path: Path) -> tuple[tuple, np.dtype]:
    """Shape and dtype of a .npy file from its header (no data read)."""
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _, dtype = read(f)
        return tuple(shape), dtype


def _check_tolerance(root: Path, oid: int, n: int, rep: RootReport) -> None:
    """graspnet-baseline's tolerance labels: optional (only that model trains on them), but malformed is a problem."""
    path = layout.tolerance_label_path(root, oid)
    if not path.is_file():
        rep.warnings.append(f"{path}: missing; graspnet-baseline training needs it; build it with `modfl data labels ROOT`")
        return
    try:
        shape, dtype = npy_header(path)
        size = path.stat().st_size
    except (ValueError, OSError, EOFError) as exc:
        rep.problems.append(f"{path}: unreadable or corrupt ({exc})")
        return
    if not _shape_ok(shape, (n if n >= 0 else None, 300, 12, 4)) or dtype.kind != "f":
        rep.problems.append(f"{path}: has shape {shape} {dtype}, expected ({n},300,12,4) float like "
                            f"grasp_label/{oid:03d}_labels.npz")
    elif size < int(np.prod(shape)) * dtype.itemsize:
        rep.problems.append(f"{path}: truncated ({size} bytes for a {shape} {dtype} array)")


def _check_collision(root: Path, s: int, ids: list[int], label_np: dict[int, int], rep: RootReport) -> None:
    P = rep.problems.append
    path = layout.collision_label_path(root, s)
    if not path.is_file():
        P(f"{path}: missing (scene collision labels)")
        return
    try:
        h = npz_headers(path)
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        P(f"{path}: unreadable, truncated or corrupt ({exc})")
        return
    for i, oid in enumerate(ids):
        key = f"arr_{i}"
        if key not in h:
            P(f"{path}: member {key!r} (object {oid}) missing")
            continue
        n = label_np.get(oid, -1)
        if not _shape_ok(h[key][0], (n if n >= 0 else None, 300, 12, 4)):
            P(f"{path}: member {key!r} has shape {h[key][0]}, expected ({n},300,12,4) like grasp_label/{oid:03d}_labels.npz")


def _check_economic(root: Path, s: int, n_obj: int, rep: RootReport) -> None:
    path = layout.economic_label_path(root, s)
    if not path.is_file():
        rep.warnings.append(f"{path}: missing; EconomicGrasp training labels are needed to train; build them with `modfl data labels ROOT`")
        return
    try:
        h = npz_headers(path)
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        rep.problems.append(f"{path}: unreadable, truncated or corrupt ({exc})")
        return
    n = h.get("points", ((-1,), None))[0][0]
    for k, shape in ECONOMIC_FIELDS.items():
        if k not in h:
            rep.problems.append(f"{path}: member {k!r} missing")
        elif not _shape_ok(h[k][0], shape) or h[k][0][0] != n:
            rep.problems.append(f"{path}: member {k!r} has shape {h[k][0]}, expected {n} rows like points")
