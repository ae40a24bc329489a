"""The GPD task plugin (`gpd`): GraspNet-format data split into clients, and GraspNet AP evaluation.

Data: a GraspNet-1Billion root (`--data-root`), or, by default, the embedded synthetic benchmark, generated once into
the cache (`$MODFL_CACHE`, else `$XDG_CACHE_HOME/modfl`, else `~/.cache/modfl`) and reused. Train scenes are dealt to
clients as n x k disjoint scenes (`--scenes-per-client`, IID or non-IID by object family, `--partition`); the
assignment is written to the run directory (`data.json`). Evaluation scores the model's grasps on the seen, similar
and novel test splits with the GraspNet AP procedure (`modfl.grasp.eval`) and reports AP, AP_0.8 and AP_0.4 in percent
per split and their mean as `overall` (the paper's "Overall"), with `--top-k` grasps per frame (GraspNet: 50; the
paper: 10).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from torch import nn

from modfl.core.params import Configurable, Knob
from modfl.core.plugins import TaskSpec
from modfl.core.task import Task
from modfl.errors import ConfigError
from modfl.grasp.eval import SceneLoader, evaluate_frame
from modfl.grasp.eval.predict import iter_predictions
from modfl.grasp.partition import check_alpha, partition_scenes, read_scene_objects, scene_family_mix
from modfl.grasp.reader import GraspNetFrames, list_scenes
from modfl.grasp import layout

EVAL_SPLITS = layout.EVAL_SPLITS


def cache_dir() -> Path:
    if os.environ.get("MODFL_CACHE"):
        return Path(os.environ["MODFL_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "modfl"


class PhaseSeededFrames:
    """A client's frames whose sampling/augmentation stream follows the global numpy RNG.

    The trainer seeds the global RNGs per (run, round, phase, client); drawing each sample's stream from it makes the
    augmentation differ between rounds yet be identical on a rerun or a resume.
    """

    def __init__(self, frames: GraspNetFrames):
        self.frames = frames

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict:
        self.frames.set_epoch(int(np.random.randint(0, 2**31 - 1)))
        return self.frames[i]


class GPDTask(Task, Configurable):
    splits = EVAL_SPLITS
    primary_metric = "AP"
    summary_split = "overall"      # pooled over the splits (evaluate_splits); the paper's "Overall" column
    config_where = "task gpd"
    # the task's parameters, declared once: flags, config keys and validation derive from these knobs
    data_root = Knob(str, "", "GraspNet-1B root (default: the embedded synthetic benchmark, generated once)")
    synth_preset = Knob(str, "default", "synthetic benchmark preset when no --data-root is given",
                        choices=("ci", "default", "benchmark", "regime"))
    synth_scenes = Knob(int, 0, "train scenes the synthetic benchmark generates (0: the preset's)", min=0, max=100,
                        neutral=0)
    synth_views = Knob(int, 0, "camera views (frames) per synthetic scene (0: the preset's); more views, more local "
                       "steps per epoch", min=0, neutral=0)
    scenes_per_client = Knob(int, 0, "train scenes per client (0: all train scenes split evenly)", min=0)
    partition = Knob(str, "iid", "client partition: iid, family (non-IID by object family) or objects (each robot "
                     "mostly its own objects, Dirichlet --alpha)", choices=("iid", "family", "objects"))
    alpha = Knob(float, 0.3, "Dirichlet concentration over objects for --partition objects (> 0; small: robots with "
                 "their own objects, large: towards iid)", neutral=0.3)
    camera = Knob(str, layout.DEFAULT_CAMERA, "camera", choices=layout.CAMERAS)
    num_points = Knob(int, 0, "points sampled per frame (0: the model's)", min=0)
    top_k = Knob(int, 50, "grasps per frame scored by AP (GraspNet 50; the paper 10)", min=1)
    batch_size = Knob(int, 2, "local batch size (scenes)", min=1)
    augment = Knob(bool, True, "x-flip and rotation augmentation of training frames")
    contacts = Knob(str, "sdf", "force-closure contacts: sdf (graspnetAPI's, comparable to published AP) or mesh "
                    "(exact raycast)", choices=("sdf", "mesh"))
    eval_frames = Knob(int, 0, "evaluate only the first N frames of each split (0: all)", min=0)

    def __init__(self, num_clients: int, seed: int, hints: dict | None = None, **knobs):
        self.configure(knobs)
        scenes_per_client = self.scenes_per_client
        partition, camera, augment = self.partition, self.camera, self.augment
        hints = hints or {}
        self.num_points = self.num_points or int(hints.get("num_points", 20000))
        self._collate = hints.get("collate")
        # which training labels the model reads (the reader's label_format; EconomicGrasp's unless the model says)
        self.label_format = str(hints.get("label_format", "economic"))
        if partition == "objects":
            check_alpha(self.alpha, "--alpha")
        self.root, self.source = self._data_root()
        train_ids = [s for s in list_scenes(self.root) if s in layout.split_range("train")]
        if not train_ids:
            raise ConfigError(f"{self.root}: no train scenes (ids 0..99); check --data-root")
        k = scenes_per_client or max(1, len(train_ids) // num_clients)
        mix = scene_family_mix(self.root, train_ids) if partition == "family" else None
        objs = read_scene_objects(self.root, train_ids) if partition == "objects" else None
        self.client_scenes = partition_scenes(train_ids, num_clients, k, mode=partition, seed=seed, family_mix=mix,
                                              alpha=self.alpha, scene_objects=objs)
        self._clients = [PhaseSeededFrames(GraspNetFrames(self.root, scene_ids=sc, camera=camera,
                                                          num_points=self.num_points, augment=augment, seed=seed + c,
                                                          label_format=self.label_format))
                         for c, sc in enumerate(self.client_scenes)]
        self._eval_sets: dict[str, GraspNetFrames] = {}
        self._loader = SceneLoader(self.root, camera)
        self.partition_mode = partition

    def _data_root(self) -> tuple[Path, dict]:
        """The root the task reads and how the run records it: --data-root, else the synthetic benchmark."""
        if self.data_root:
            return Path(self.data_root), {"data_root": str(self.data_root)}
        from modfl.grasp.synth.generate import prepare_synthetic
        overrides = {"train_scenes": self.synth_scenes or None, "views": self.synth_views or None}
        root = prepare_synthetic(cache_dir() / "synth", self.synth_preset, progress=True, **overrides)
        return root, {"synthetic": self.synth_preset, "root": str(root),
                      **{k: v for k, v in overrides.items() if v is not None}}

    @property
    def num_clients(self) -> int:
        return len(self._clients)

    def client_dataset(self, client_id: int) -> Sequence[Any]:
        return self._clients[client_id]

    def collate(self, samples: list[Any]) -> Any:
        # the batch layout belongs to the model: its plugin declares ModelSpec.collate, which arrives as a hint
        if self._collate is None:
            raise ConfigError("the gpd task has no batch layout of its own; the model plugin must declare "
                              "ModelSpec.collate")
        return self._collate(samples)

    def describe(self) -> dict[str, Any]:
        part = {"alpha": self.alpha} if self.partition_mode == "objects" else {}
        return {**self.source, "camera": self.camera, "partition": self.partition_mode, **part, "contacts": self.contacts,
                "client_scenes": {str(c): sc for c, sc in enumerate(self.client_scenes)}}

    def _eval_set(self, split: str) -> GraspNetFrames | None:
        if split not in self._eval_sets:
            ids = [s for s in list_scenes(self.root) if s in layout.split_range(split)]
            if not ids:
                return None
            self._eval_sets[split] = GraspNetFrames(self.root, scene_ids=ids, camera=self.camera,
                                                    num_points=self.num_points, augment=False, labels=False, seed=0)
        return self._eval_sets[split]

    def _precisions(self, model: nn.Module, split: str) -> np.ndarray | None:
        """The (frames, top_k, 6) precision stack of one test split, or None when the root has none of its scenes."""
        ds = self._eval_set(split)
        if ds is None:
            return None
        idx = list(range(len(ds)))
        if self.eval_frames:
            idx = idx[: self.eval_frames]
        precisions = [evaluate_frame(grasps, self._loader.frame(scene_id, ann_id), top_k=self.top_k,
                                     contacts=self.contacts).precision
                      for scene_id, ann_id, grasps in iter_predictions(model, ds, idx, self.batch_size)]
        return np.stack(precisions)

    @staticmethod
    def _metrics(p: np.ndarray) -> dict[str, float]:
        ap_mu = p.mean(axis=(0, 1))                      # per mu in (0.2, 0.4, ..., 1.2)
        return {"AP": float(100 * p.mean()), "AP_0.8": float(100 * ap_mu[3]), "AP_0.4": float(100 * ap_mu[1]),
                "frames": float(p.shape[0])}

    def evaluate(self, model: nn.Module, split: str) -> dict[str, float]:
        p = self._precisions(model, split)
        return {} if p is None else self._metrics(p)

    def evaluate_splits(self, model: nn.Module, splits: Sequence[str]) -> dict[str, dict[str, float]]:
        stacks = {s: self._precisions(model, s) for s in splits}
        out = {s: self._metrics(p) for s, p in stacks.items() if p is not None}
        present = [stacks[s] for s in EVAL_SPLITS if stacks.get(s) is not None]
        if present:
            # pooled over every frame scored, as graspnetAPI's eval_all and `modfl eval` do (with equal frame counts
            # per split this is the mean of the split APs)
            out[self.summary_split] = self._metrics(np.concatenate(present))
        return out


def precheck(data_root: str = "", camera: str = "kinect", partition: str = "iid", alpha: float = 0.3,
             **_knobs) -> None:
    """A given data root is checked (layout, and the first and last frame of each scene) before training starts:
    a missing models/ or label file would otherwise fail minutes in. The synthetic benchmark is right by
    construction. A root without any test scene cannot give the AP every run reports, so it is refused.
    `--partition objects` with alpha <= 0 is refused before any data is generated."""
    if partition == "objects":
        check_alpha(alpha, "--alpha")
    if not data_root:
        return
    from modfl.grasp.rootcheck import check_root
    rep = check_root(data_root, deep=False, cameras=(camera,))
    rep.raise_if_bad()
    if not any(s in layout.split_range(sp) for s in rep.scenes for sp in EVAL_SPLITS):
        raise ConfigError(f"{data_root}: holds no test scene (seen 100-129, similar 130-159, novel 160-189), so no AP "
                          "can be computed; add test scenes (e.g. modfl data synth --test-scenes N)")


def build(num_clients: int, seed: int, hints: dict | None = None, **knobs) -> GPDTask:
    return GPDTask(num_clients, seed, hints=hints, **knobs)


PLUGIN = TaskSpec(
    name="gpd",
    description="6-DoF grasp pose detection on GraspNet-format data (synthetic by default), GraspNet AP evaluation",
    factory=build,
    config=GPDTask,           # the parameters are GPDTask's knobs
    precheck=precheck,
    # the default synthetic benchmark has 20 train scenes: 4 clients x 5 scenes, the paper's scenes per client
    run_defaults={"clients": 4, "rounds": 12},
)
