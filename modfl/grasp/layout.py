"""Where things live in a GraspNet-1Billion root, and the dataset's fixed conventions.

Everything path-shaped goes through these helpers so the reader, the root checker and the synthetic
writer cannot disagree about a file name.
"""

from __future__ import annotations

from pathlib import Path

from modfl.errors import DataError

CAMERAS = ("kinect", "realsense")
DEFAULT_CAMERA = "kinect"

# GraspNet-1B split ranges (graspnetAPI / graspnet-baseline); membership is by scene id only. This is the one table of
# them: the reader, the synthetic writer, the task and the evaluator all derive their splits from it.
SPLIT_RANGES: dict[str, range] = {
    "train": range(0, 100),
    "test": range(100, 190),
    "test_seen": range(100, 130),
    "test_similar": range(130, 160),
    "test_novel": range(160, 190),
}
SPLIT_ALIASES = {"seen": "test_seen", "similar": "test_similar", "novel": "test_novel"}
# the evaluation's groups, in graspnetAPI's order (its eval_seen / eval_similar / eval_novel)
EVAL_SPLITS = ("seen", "similar", "novel")
EVAL_SPLIT_RANGES: dict[str, range] = {name: SPLIT_RANGES[SPLIT_ALIASES[name]] for name in EVAL_SPLITS}

# Upstream sample intrinsics (utils.get_camera_intrinsic); the per-scene camK.npy is the authority.
DEFAULT_INTRINSICS = {
    "kinect": (631.55, 631.21, 638.43, 366.50),
    "realsense": (927.17, 927.37, 651.32, 349.62),
}

FACTOR_DEPTH = 1000.0
ECONOMIC_DIR = "economic_grasp_label_300views"
MANIFEST_NAME = "modfl_synth.json"
LIBRARY_JSON = "modfl_objects.json"


def split_range(split: str) -> range:
    key = SPLIT_ALIASES.get(split, split)
    if key not in SPLIT_RANGES:
        raise DataError(f"unknown split {split!r}; use one of {', '.join(list(SPLIT_RANGES) + list(SPLIT_ALIASES))}")
    return SPLIT_RANGES[key]


def eval_split_of(scene_id: int) -> str | None:
    """The test split ("seen", "similar", "novel") holding `scene_id`, or None for a train or custom scene."""
    for name, ids in EVAL_SPLIT_RANGES.items():
        if scene_id in ids:
            return name
    return None


def eval_split_ranges_text() -> str:
    """The test splits' scene ids for messages: "seen 100-129, similar 130-159, novel 160-189"."""
    return ", ".join(f"{name} {ids.start}-{ids.stop - 1}" for name, ids in EVAL_SPLIT_RANGES.items())


def check_camera(camera: str) -> str:
    if camera not in CAMERAS:
        raise DataError(f"unknown camera {camera!r}; GraspNet-1B cameras are {' and '.join(CAMERAS)}")
    return camera


def scene_name(scene_id: int) -> str:
    return f"scene_{scene_id:04d}"


def scene_dir(root: Path, scene_id: int) -> Path:
    return Path(root) / "scenes" / scene_name(scene_id)


def camera_dir(root: Path, scene_id: int, camera: str) -> Path:
    return scene_dir(root, scene_id) / camera


def frame_paths(root: Path, scene_id: int, camera: str, ann_id: int) -> dict[str, Path]:
    cam = camera_dir(root, scene_id, camera)
    f = f"{ann_id:04d}"
    return {
        "rgb": cam / "rgb" / f"{f}.png",
        "depth": cam / "depth" / f"{f}.png",
        "label": cam / "label" / f"{f}.png",
        "meta": cam / "meta" / f"{f}.mat",
        "annotation": cam / "annotations" / f"{f}.xml",
        "graspness": Path(root) / "graspness" / scene_name(scene_id) / camera / f"{f}.npy",
    }


def object_label_path(root: Path, obj_id: int) -> Path:
    return Path(root) / "grasp_label" / f"{obj_id:03d}_labels.npz"


def collision_label_path(root: Path, scene_id: int) -> Path:
    return Path(root) / "collision_label" / scene_name(scene_id) / "collision_labels.npz"


def tolerance_label_path(root: Path, obj_id: int) -> Path:
    """graspnet-baseline's tolerance labels (`generate_tolerance_label.py`), kept in the root."""
    return Path(root) / "tolerance" / f"{obj_id:03d}_tolerance.npy"


def economic_label_path(root: Path, scene_id: int) -> Path:
    return Path(root) / ECONOMIC_DIR / f"{scene_name(scene_id)}_labels.npz"


def model_dir(root: Path, obj_id: int) -> Path:
    return Path(root) / "models" / f"{obj_id:03d}"
