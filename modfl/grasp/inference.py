"""Grasps for a robot: observations in, ranked GraspNet 17-float rows in the camera frame out (``modfl.grasp.predict``).

Per frame: sample the model's number of points from the observed cloud (``sample_indices``, the reader's rule,
seeded by the caller, so ``seed=(0, 0, scene, frame)`` reproduces ``modfl eval``'s sample of that frame) → the GPD
model's ``predict`` on the batch (one forward pass for all frames) → optional model-free collision filtering
against the frame's whole observed cloud (``modfl.grasp.collision``) → grasp NMS (``modfl.grasp.nms``, 3 cm, 30°)
→ descending score → top-k. Any GPD model plugin works (the contract of ``modfl.grasp.eval.predict``).

No global state: a :class:`GraspPredictor` owns its model and options; sampling uses a generator made from the
seed for each frame (a frame's grasps do not depend on the rest of the batch), and neither torch's nor numpy's
global RNG is read or advanced.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from modfl.errors import UserError
from modfl.grasp.collision import CollisionConfig, filter_collisions
from modfl.grasp.eval.predict import _as_grasp_array
from modfl.grasp.geometry import COL_SCORE, COLS_ROTATION, COLS_TRANSLATION
from modfl.grasp.nms import DEFAULT_ROTATION_THRESH, DEFAULT_TRANSLATION_THRESH, grasp_nms
from modfl.grasp.observation import Observation
from modfl.grasp.pointcloud import sample_indices


@dataclass(frozen=True)
class PredictOptions:
    """Post-processing. ``top_k`` 0 keeps every grasp; ``collision_thresh`` 0 switches collision filtering off."""

    top_k: int = 50
    nms: bool = True
    nms_translation: float = DEFAULT_TRANSLATION_THRESH
    nms_rotation: float = DEFAULT_ROTATION_THRESH
    collision_thresh: float = 0.01
    collision_voxel: float = 0.01
    approach_dist: float = 0.05
    empty_thresh: float = 0.0

    def validate(self) -> "PredictOptions":
        if self.top_k < 0:
            raise UserError(f"top-k is {self.top_k}; it must be ≥ 0 (0 keeps every grasp)")
        if not (self.nms_translation >= 0 and 0 <= self.nms_rotation <= math.pi):
            raise UserError("NMS thresholds must be a distance ≥ 0 m and an angle in [0, π] rad")
        self.collision.validate()
        return self

    @property
    def collision(self) -> CollisionConfig:
        return CollisionConfig(collision_thresh=self.collision_thresh, voxel_size=self.collision_voxel,
                               approach_dist=self.approach_dist, empty_thresh=self.empty_thresh)


@dataclass
class Prediction:
    """Ranked grasps of one frame: (K, 17) float32 rows, camera frame, descending score.

    ``counts``: observed points, sampled points, grasps from the network, after collision filtering, after NMS,
    returned. ``timings`` (seconds, this frame's share): ``pre_s`` (building the observation, sampling, transfer),
    ``net_s`` (the forward pass and decoding, divided over the batch), ``post_s`` (collision, NMS, top-k).
    ``reason`` says why a frame has no grasps before the network (an empty observation: no valid depth); it is
    empty otherwise (zero grasps can also mean every grasp collided: see ``counts``).
    """

    grasps: np.ndarray
    counts: dict[str, int] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    source: str = ""
    reason: str = ""

    @classmethod
    def for_empty(cls, obs: Observation) -> "Prediction":
        """Zero grasps for an empty observation, with its reason; the network is not run."""
        counts = dict.fromkeys(("observed", "sampled", "raw", "after_collision", "after_nms", "returned"), 0)
        timings = {"pre_s": obs.prep_s, "net_s": 0.0, "post_s": 0.0}
        return cls(np.zeros((0, 17), np.float32), counts, timings, obs.source, obs.reason or "the observation is empty")

    def __len__(self) -> int:
        return len(self.grasps)

    @property
    def scores(self) -> np.ndarray:
        return self.grasps[:, COL_SCORE]

    @property
    def rotations(self) -> np.ndarray:
        """(K, 3, 3): columns approach, closing axis, finger-height axis."""
        return self.grasps[:, COLS_ROTATION].reshape(-1, 3, 3)

    @property
    def translations(self) -> np.ndarray:
        return self.grasps[:, COLS_TRANSLATION]

    def poses(self, target_from_camera: np.ndarray | None = None) -> np.ndarray:
        """(K, 4, 4) grasp frames; in another frame (e.g. the robot base) given its 4×4 pose of the camera."""
        T = np.tile(np.eye(4), (len(self.grasps), 1, 1))
        T[:, :3, :3] = self.rotations
        T[:, :3, 3] = self.translations
        return T if target_from_camera is None else np.asarray(target_from_camera, dtype=np.float64) @ T

    def to_dict(self) -> dict:
        return {
            "frame": "camera optical frame (x right, y down, z forward), metres",
            "row_layout": "score, width, height, depth, R (9, row-major; columns approach, closing, height), t (3), object_id",
            "source": self.source,
            "reason": self.reason,
            "counts": dict(self.counts),
            "timings_s": {k: float(v) for k, v in self.timings.items()},
            "grasps": [
                {"score": float(g[0]), "width": float(g[1]), "height": float(g[2]), "depth": float(g[3]),
                 "rotation": g[4:13].reshape(3, 3).astype(float).tolist(), "translation": g[13:16].astype(float).tolist()}
                for g in self.grasps
            ],
        }


def _as_generator(seed) -> np.random.Generator:
    try:
        return np.random.default_rng(seed)
    except (TypeError, ValueError):
        raise UserError(f"sampling seed {seed!r}: pass a non-negative int or a sequence of them") from None


class GraspPredictor:
    """A GPD model plus everything needed to turn observations into ranked grasps. Build it once, call it per frame."""

    def __init__(self, model: torch.nn.Module, num_points: int | None = None, options: PredictOptions = PredictOptions(),
                 info: dict | None = None):
        if not hasattr(model, "predict"):
            raise UserError(f"{type(model).__name__} has no predict(); a GPD model plugin is needed")
        self.model = model.eval()
        self.num_points = int(num_points or getattr(model, "num_points", 20000))
        if self.num_points < 1:
            raise UserError(f"num_points is {self.num_points}; it must be ≥ 1")
        self.options = options.validate()
        self.info = dict(info or {})

    @classmethod
    def from_checkpoint(cls, checkpoint: str | Path, device: str = "cpu", options: PredictOptions = PredictOptions(),
                        num_points: int | None = None) -> "GraspPredictor":
        """From a run directory (its final model, else its newest round) or a checkpoint .safetensors inside one."""
        from modfl.grasp.eval.checkpoint import load_model, model_num_points, resolve_checkpoint, run_config

        run_dir, weights = resolve_checkpoint(Path(checkpoint))
        cfg = run_config(run_dir)
        spec, model, meta = load_model(cfg, weights, device)
        info = {"checkpoint": str(weights), "run_dir": str(run_dir), "round": meta.get("round"), "model": spec.name,
                "preset": cfg["model"].get("preset", spec.default_preset)}
        return cls(model, num_points or model_num_points(cfg, spec, model), options, info)

    @property
    def device(self) -> torch.device:
        try:
            return next(self.model.parameters()).device
        except StopIteration:
            return torch.device("cpu")

    def with_options(self, **changes) -> "GraspPredictor":
        """The same model with other post-processing options (the model is shared, not copied)."""
        unknown = sorted(set(changes) - set(PredictOptions.__dataclass_fields__))
        if unknown:
            raise UserError(f"unknown predict option(s) {', '.join(unknown)}; "
                            f"known: {', '.join(PredictOptions.__dataclass_fields__)}")
        return GraspPredictor(self.model, self.num_points, replace(self.options, **changes), self.info)

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def sample(self, obs: Observation, seed: Any = 0) -> np.ndarray:
        """The (num_points, 3) float32 points the network sees for this observation and seed."""
        if obs.empty:
            raise UserError(f"{obs.source}: {obs.reason or 'the observation is empty'}; there is nothing to sample")
        idx = sample_indices(len(obs.points), self.num_points, _as_generator(seed))
        return obs.points[idx].astype(np.float32, copy=False)

    def predict(self, observations: Observation | Sequence[Observation], seed: Any = 0) -> Prediction | list[Prediction]:
        """Ranked grasps per observation (a list in, a list out), all frames in one forward pass. An empty observation
        (a depth frame without valid depth) gets an empty :class:`Prediction` with its ``reason``; the others are
        predicted as if it were not there."""
        single = isinstance(observations, Observation)
        obs = [observations] if single else list(observations)
        for o in obs:
            if not isinstance(o, Observation):
                raise UserError(f"predict() takes Observation objects, got {type(o).__name__}; build them with "
                                "Observation.from_cloud / Observation.from_depth")
        full = [o for o in obs if not o.empty]
        raw, pre_share, net_share = self._forward(full, seed) if full else ([], 0.0, 0.0)
        raw_in_order = iter(raw)  # the non-empty observations' raw grasps, in their order
        out = []
        for o in obs:
            if o.empty:
                out.append(Prediction.for_empty(o))
                continue
            t3 = time.perf_counter()
            grasps, counts = self.postprocess(o, _as_grasp_array(next(raw_in_order), o.source))
            counts = {"observed": int(len(o.points)), "sampled": self.num_points, **counts}
            timings = {"pre_s": o.prep_s + pre_share, "net_s": net_share, "post_s": time.perf_counter() - t3}
            out.append(Prediction(grasps, counts, timings, o.source))
        return out[0] if single else out

    def _forward(self, obs: list[Observation], seed: Any) -> tuple[list, float, float]:
        """The network's raw grasps per (non-empty) observation, and each frame's share of the pre and net time."""
        t0 = time.perf_counter()
        clouds = torch.from_numpy(np.stack([self.sample(o, seed) for o in obs])).to(self.device)
        self._sync()
        t1 = time.perf_counter()
        with torch.no_grad():
            raw = self.model.predict({"point_clouds": clouds})
        self._sync()
        t2 = time.perf_counter()
        if len(raw) != len(obs):
            raise UserError(f"model.predict returned {len(raw)} grasp arrays for a batch of {len(obs)} clouds")
        return list(raw), (t1 - t0) / len(obs), (t2 - t1) / len(obs)

    __call__ = predict

    def postprocess(self, obs: Observation, grasps: np.ndarray) -> tuple[np.ndarray, dict[str, int]]:
        """Collision filtering (if on), NMS (if on), descending score, top-k."""
        opt = self.options
        counts = {"raw": int(len(grasps))}
        if opt.collision.enabled and len(grasps):
            grasps, _ = filter_collisions(obs.points, grasps, opt.collision, self.device)
        counts["after_collision"] = int(len(grasps))
        if opt.nms:
            order = grasp_nms(grasps, opt.nms_translation, opt.nms_rotation)
        else:
            order = np.argsort(-grasps[:, COL_SCORE], kind="stable")
        grasps = grasps[order]
        counts["after_nms"] = int(len(grasps))
        if opt.top_k:
            grasps = grasps[:opt.top_k]
        counts["returned"] = int(len(grasps))
        return np.ascontiguousarray(grasps, dtype=np.float32), counts


def predict(model, cloud=None, *, depth=None, intrinsics=None, mask=None, depth_scale: float = 1000.0, seed: Any = 0,
            device: str = "cpu", num_points: int | None = None, **options) -> Prediction | list[Prediction]:
    """Ranked camera-frame grasps for one frame or a batch.

    ``model``: a :class:`GraspPredictor`, a GPD ``torch.nn.Module``, or a checkpoint path (loaded on every call: in a
    control loop build a ``GraspPredictor`` once instead). Give either ``cloud`` ((N, 3) array, or a list of them) or
    ``depth`` ((H, W) array, or a list of them) with ``intrinsics`` (3×3 or fx, fy, cx, cy; one for all
    frames or a list) and optionally ``mask`` (the workspace, nonzero = keep; one or a list). ``options`` are
    :class:`PredictOptions` fields (``top_k``, ``nms``, ``collision_thresh``, ...). A list in gives a list out.
    """
    if (cloud is None) == (depth is None):
        raise UserError("give exactly one of cloud= (points) or depth= (with intrinsics=)")
    unknown = sorted(set(options) - set(PredictOptions.__dataclass_fields__))
    if unknown:
        raise UserError(f"unknown predict option(s) {', '.join(unknown)}; known: {', '.join(PredictOptions.__dataclass_fields__)}")
    if isinstance(model, GraspPredictor):
        predictor = model.with_options(**options) if options else model
    elif isinstance(model, torch.nn.Module):
        predictor = GraspPredictor(model, num_points, PredictOptions(**options))
    elif isinstance(model, (str, Path)):
        predictor = GraspPredictor.from_checkpoint(model, device, PredictOptions(**options), num_points)
    else:
        raise UserError(f"model is a {type(model).__name__}; pass a GraspPredictor, a GPD model or a checkpoint path")

    if cloud is not None:
        batched = isinstance(cloud, (list, tuple))
        obs = [Observation.from_cloud(c, f"cloud {i}" if batched else "cloud") for i, c in enumerate(cloud if batched else [cloud])]
    else:
        if intrinsics is None:
            raise UserError("depth= needs intrinsics= (a 3x3 K or fx, fy, cx, cy)")
        # only a list is a batch: a 3-D array would be ambiguous between a stack and an (H, W, C) image
        batched = isinstance(depth, (list, tuple))
        depths = list(depth) if batched else [depth]
        if batched:
            Ks = _per_frame(intrinsics, len(depths), "intrinsics", lambda k: np.shape(k) in ((3, 3), (4,)))
            masks = _per_frame(mask, len(depths), "mask", lambda m: m is None or np.ndim(m) == 2)
        else:
            Ks, masks = [intrinsics], [mask]
        obs = [Observation.from_depth(d, k, m, depth_scale, f"depth {i}" if batched else "depth")
               for i, (d, k, m) in enumerate(zip(depths, Ks, masks))]
    result = predictor.predict(obs, seed)
    return result if batched else result[0]


def _per_frame(value, n: int, name: str, is_single) -> list:
    if is_single(value):
        return [value] * n
    values = list(value)
    if len(values) != n:
        raise UserError(f"{name}: {len(values)} given for {n} depth images; pass one for all or one per image")
    return values
