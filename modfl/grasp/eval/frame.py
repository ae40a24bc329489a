"""GraspNet AP of one frame: graspnetAPI's ``eval_grasp`` + per-frame precision, array in, array out.

Steps (graspnetAPI order):
1. widths clipped to [0, max_width] (negative widths become 0, as graspnetAPI does);
2. grasp NMS (3 cm, 30°);
3. each grasp goes to the object owning the nearest posed model point;
4. per object the ``per_object`` (10) best, then only those scoring at least the ``top_k``-th best of
   that union (ties may keep a few more; only the first ``top_k`` are ranked);
5. collision/empty check with the gripper against all posed model points plus the table, cropped to
   the grasp's object bounding box ± 5 cm (``table="points"``: graspnetAPI's point grid;
   ``"plane"``: the analytic table plane; ``"none"``);
6. min-friction score by force closure for the grasps that pass, −1 otherwise; contacts come from
   Dex-Net's march on the object's voxel SDF (``contacts="sdf"``, graspnetAPI's own procedure, the
   default) or from exact raycasts on its mesh (``contacts="mesh"``);
7. grasps ranked by confidence; P@k(μ) = #{i ≤ min(k, n): 0 < s_i ≤ μ} / k for k = 1..top_k.

AP values are percentages (as in papers): AP = 100 · mean(precision), AP_μ = 100 · mean over k.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from modfl.errors import UserError
from modfl.grasp.eval.scene import SceneGeometry
from modfl.grasp.forceclosure import FRICTION_COEFS, min_friction_at
from modfl.grasp.geometry import COL_SCORE, COL_WIDTH, GraspFields, split_grasp_array, validate_grasp_array
from modfl.grasp.gripper import GRASPNET_GRIPPER, GripperModel, check_plane, check_points
from modfl.grasp.nms import grasp_nms

TABLE_MODES = ("points", "plane", "none")
CONTACT_MODES = ("sdf", "mesh")
CROP_MARGIN = 0.05


@dataclass
class FrameResult:
    """Outcome of one frame; ``precision`` is (top_k, 6) over μ = 0.2 … 1.2."""

    precision: np.ndarray
    grasps: np.ndarray = field(repr=False)  # (n, 17) the ranked, evaluated grasps
    min_friction: np.ndarray = field(repr=False)  # (n,) score per evaluated grasp, −1 = failed
    collision: np.ndarray = field(repr=False)  # (n,) collided with the scene (fingers / bottom)
    empty: np.ndarray = field(repr=False)  # (n,) fewer than empty_thresh points between the fingers
    object_index: np.ndarray = field(repr=False)  # (n,) index into scene.objects
    num_input: int = 0
    num_after_nms: int = 0

    @property
    def ap(self) -> float:
        return 100.0 * float(self.precision.mean())

    @property
    def ap_mu(self) -> np.ndarray:
        return 100.0 * self.precision.mean(axis=0)

    @property
    def counts(self) -> dict[str, int]:
        return {
            "input": self.num_input,
            "after_nms": self.num_after_nms,
            "evaluated": int(len(self.min_friction)),
            "collision": int(self.collision.sum()),
            "empty": int(self.empty.sum()),
            "success_1.2": int((self.min_friction > 0).sum()),
        }


def precision_at_k(min_friction: np.ndarray, top_k: int, coefs: np.ndarray = FRICTION_COEFS) -> np.ndarray:
    """(top_k, len(coefs)) precision of confidence-ranked grasps; the denominator is k even if fewer exist."""
    s = np.asarray(min_friction, dtype=np.float64)[:top_k]
    success = (s[:, None] > 0) & (s[:, None] <= np.asarray(coefs)[None, :])
    hits = np.cumsum(success, axis=0)
    k = np.arange(1, top_k + 1)
    if len(s) == 0:
        return np.zeros((top_k, len(coefs)))
    # for k beyond the list the count stays at its total
    counted = hits[np.minimum(k, len(s)) - 1]
    return counted / k[:, None]


def assign_objects(translations: np.ndarray, posed_points: list[np.ndarray]) -> np.ndarray:
    """Index of the object owning each grasp's nearest model point."""
    owner = np.concatenate([np.full(len(p), i) for i, p in enumerate(posed_points)])
    _, nearest = cKDTree(np.concatenate(posed_points)).query(translations)
    return owner[nearest]


def select_top(scores: np.ndarray, object_index: np.ndarray, num_objects: int, top_k: int, per_object: int) -> np.ndarray:
    """Row indices kept by graspnetAPI's rule (rows are already in descending score)."""
    per_obj = [np.flatnonzero(object_index == i)[:per_object] for i in range(num_objects)]
    union = np.concatenate(per_obj)
    if len(union) == 0:
        return union
    ranked = np.sort(scores[union])[::-1]
    threshold = ranked[min(top_k, len(ranked)) - 1]
    return np.concatenate([rows[scores[rows] >= threshold] for rows in per_obj])


def evaluate_frame(
    grasps: np.ndarray,
    scene: SceneGeometry,
    top_k: int = 50,
    *,
    per_object: int = 10,
    table: str = "points",
    contacts: str = "sdf",
    max_width: float = 0.1,
    gripper: GripperModel = GRASPNET_GRIPPER,
    coefs: np.ndarray = FRICTION_COEFS,
    source: str | None = None,
) -> FrameResult:
    """Score (N, 17) camera-frame grasps on one frame (see the module docstring for the steps)."""
    _check_options(scene, top_k, table, contacts)
    g = validate_grasp_array(grasps, source or scene.name).copy()
    num_input = len(g)
    g[:, COL_WIDTH] = np.clip(g[:, COL_WIDTH], 0.0, max_width)

    g = g[grasp_nms(g)]
    num_after_nms = len(g)
    if num_after_nms == 0:
        return FrameResult(
            precision=np.zeros((top_k, len(coefs))),
            grasps=g[:0],
            min_friction=np.zeros(0),
            collision=np.zeros(0, bool),
            empty=np.zeros(0, bool),
            object_index=np.zeros(0, np.int64),
            num_input=num_input,
            num_after_nms=num_after_nms,
        )

    posed = scene.posed_points()
    owner = assign_objects(split_grasp_array(g).translation, posed)
    rows = select_top(g[:, COL_SCORE], owner, len(posed), top_k, per_object)
    g, owner = g[rows], owner[rows]
    f = split_grasp_array(g)
    cloud = _collision_cloud(scene, posed, table)
    collision = np.zeros(len(g), bool)
    empty = np.zeros(len(g), bool)
    min_friction = np.full(len(g), -1.0)
    for i in np.unique(owner):
        sel = np.flatnonzero(owner == i)
        collision[sel], empty[sel], min_friction[sel] = _score_object(scene, i, posed[i], cloud, f, sel, table,
                                                                      contacts, gripper, coefs)

    rank = np.argsort(-g[:, COL_SCORE], kind="stable")
    return FrameResult(
        precision=precision_at_k(min_friction[rank], top_k, coefs),
        grasps=g[rank],
        min_friction=min_friction[rank],
        collision=collision[rank],
        empty=empty[rank],
        object_index=owner[rank],
        num_input=num_input,
        num_after_nms=num_after_nms,
    )


def _check_options(scene: SceneGeometry, top_k: int, table: str, contacts: str) -> None:
    if top_k < 1:
        raise UserError(f"top_k is {top_k}; it must be ≥ 1 (GraspNet uses 50, the paper also reports 10)")
    if table not in TABLE_MODES:
        raise UserError(f"table mode {table!r} is unknown; use one of {', '.join(TABLE_MODES)}")
    if contacts not in CONTACT_MODES:
        raise UserError(f"contact backend {contacts!r} is unknown; use sdf (graspnetAPI's) or mesh (exact raycasts)")
    if len(scene.objects) == 0:
        raise UserError(f"{scene.name}: the frame has no objects to evaluate against")


def _collision_cloud(scene: SceneGeometry, posed: list[np.ndarray], table: str) -> np.ndarray:
    """The points a gripper may hit: every posed model point, plus the table grid's points near the objects."""
    cloud = list(posed)
    if table == "points" and scene.table_points is not None:
        # one pass over the ~94k table points keeps only those that can fall in some object's crop box
        models = np.concatenate(posed)
        lo, hi = models.min(axis=0) - CROP_MARGIN, models.max(axis=0) + CROP_MARGIN
        tp = scene.table_points
        cloud.append(tp[np.all((tp > lo) & (tp < hi), axis=1)])
    return np.concatenate(cloud)


def _score_object(scene: SceneGeometry, i: int, posed_i: np.ndarray, cloud: np.ndarray, f: GraspFields,
                  sel: np.ndarray, table: str, contacts: str, gripper: GripperModel,
                  coefs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(collision, empty, min_friction) of the grasps `sel` of object `i`: gripper check against the cloud cropped
    to the object's box ± 5 cm (and the table plane), then force closure for those that pass (−1 otherwise)."""
    lo, hi = posed_i.min(axis=0) - CROP_MARGIN, posed_i.max(axis=0) + CROP_MARGIN
    crop = cloud[np.all((cloud > lo) & (cloud < hi), axis=1)]
    check = check_points(crop, f.rotation[sel], f.translation[sel], f.width[sel], f.depth[sel], gripper)
    collision = check.collision.copy()
    if table == "plane" and scene.table_plane is not None:
        collision |= check_plane(
            scene.table_plane, f.rotation[sel], f.translation[sel], f.width[sel], f.depth[sel], gripper
        )
    min_friction = np.full(len(sel), -1.0)
    passed = ~(collision | check.empty)
    ok = sel[passed]
    if len(ok):
        # graspnetAPI's Dex-Net grasp: centre t + depth·R[:, 0] moved by the float32 inverse of the
        # (float32) pose, closing axis R[:, 1] rotated by the pose's transpose
        pose = scene.poses[i]
        inv = np.linalg.inv(pose.astype(np.float32)).astype(np.float64)
        centers = f.translation[ok] + f.depth[ok, None] * f.rotation[ok, :, 0]
        centers = centers @ inv[:3, :3].T + inv[:3, 3]
        axes = f.rotation[ok, :, 1] @ pose[:3, :3]
        min_friction[passed], _, _ = min_friction_at(
            scene.objects[i].contact_surface(contacts), centers, axes, f.width[ok], coefs
        )
    return collision, check.empty, min_friction
