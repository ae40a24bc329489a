"""Model-free collision filtering of predicted grasps against the observed cloud (graspnet-baseline's
``ModelFreeCollisionDetector`` semantics), vectorised, where the model runs: KD-tree candidates in numpy on a CPU,
one chunked dense torch pass on an accelerator.

The scene is the frame's whole observed cloud (not the network's sample), voxel-downsampled as open3d's
``voxel_down_sample`` does: voxel index ⌊(p − (min − s/2)) / s⌋, one point per occupied voxel at the mean of its
points. In gripper-local coordinates q = (p − t)ᵀR (x approach, y closing, z height; width w, depth d, height h,
finger width f, finger length L, approach distance a = max(approach_dist, f)) the detector counts the scene points in

* the fingers:        |q_z| < h/2,  d − L < q_x < d,            w/2 < |q_y| < w/2 + f
* the bottom plate:   |q_z| < h/2,  d − L − f < q_x ≤ d − L,     |q_y| < w/2 + f
* the shifting box:   |q_z| < h/2,  d − L − f − a < q_x ≤ d − L − f,  |q_y| < w/2 + f   (the approach path)

and divides the count by the volume of those boxes in voxels, h(2Lf + (w + 2f)f + (w + 2f)a)/s³ (+1e-6).
A grasp collides when that ratio is above ``collision_thresh``. A grasp is *empty* when the points between the
fingers (|q_z| < h/2, d − L < q_x < d, |q_y| ≤ w/2) per voxel of that box, hLw/s³, are below ``empty_thresh``
(a zero-width grasp has no such box and counts as empty). Defaults are graspnet-baseline's ``test.py``:
voxel 0.01 m, approach distance 0.05 m, threshold 0.01.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from modfl.errors import UserError
from modfl.grasp.geometry import COL_DEPTH, COL_HEIGHT, COL_WIDTH, COLS_ROTATION, COLS_TRANSLATION

FINGER_WIDTH = 0.01
FINGER_LENGTH = 0.06


@dataclass(frozen=True)
class CollisionConfig:
    """The detector's knobs (metres). ``collision_thresh`` 0 switches the filter off; ``empty_thresh`` 0 keeps
    empty grasps (upstream's default: it only reports them on request)."""

    collision_thresh: float = 0.01
    voxel_size: float = 0.01
    approach_dist: float = 0.05
    empty_thresh: float = 0.0
    finger_width: float = FINGER_WIDTH
    finger_length: float = FINGER_LENGTH

    def validate(self) -> "CollisionConfig":
        for name in ("collision_thresh", "voxel_size", "approach_dist", "empty_thresh", "finger_width", "finger_length"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise UserError(f"collision {name} is {v}; it must be a finite number ≥ 0")
        if self.voxel_size <= 0:
            raise UserError(f"collision voxel size is {self.voxel_size}; it must be > 0 m (upstream uses 0.01)")
        return self

    @property
    def enabled(self) -> bool:
        return self.collision_thresh > 0 or self.empty_thresh > 0


def voxel_downsample(points: torch.Tensor, voxel_size: float) -> torch.Tensor:
    """One point per occupied voxel, at the mean of its points (open3d's voxel_down_sample; order is not kept).

    Voxel indices are computed in float64 as open3d does, so a point on a voxel boundary lands where open3d puts it.
    """
    if points.shape[0] == 0:
        return points
    if points.device.type == "cpu":
        # numpy's unique is a radix-friendly sort, measured 40x faster than torch.unique on 200k CPU keys
        p = points.detach().numpy().astype(np.float64)
        lo = p.min(axis=0) - voxel_size / 2
        ijk = np.floor((p - lo) / voxel_size).astype(np.int64)
        dims = ijk.max(axis=0) + 1
        _, inverse = np.unique((ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2], return_inverse=True)
        inverse = inverse.reshape(-1)
        counts = np.bincount(inverse)
        mean = np.stack([np.bincount(inverse, weights=p[:, k]) for k in range(3)], axis=1) / counts[:, None]
        return torch.from_numpy(mean).to(points.dtype)
    p = points.to(torch.float64)
    lo = p.min(dim=0).values - voxel_size / 2
    ijk = torch.floor((p - lo) / voxel_size).to(torch.int64)
    dims = ijk.max(dim=0).values + 1
    # one linear key per voxel: a 1-D unique is several times faster than unique over rows
    keys = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    _, inverse = torch.unique(keys, return_inverse=True)
    n = int(inverse.max()) + 1
    sums = torch.zeros((n, 3), dtype=torch.float64, device=p.device).index_add_(0, inverse, p)
    counts = torch.bincount(inverse, minlength=n).to(torch.float64)
    return (sums / counts[:, None]).to(points.dtype)


@dataclass(frozen=True)
class CollisionResult:
    """Per grasp: collision ratio (points per voxel of the gripper's boxes), the collision and the empty mask."""

    iou: np.ndarray
    collision: np.ndarray
    empty: np.ndarray

    @property
    def rejected(self) -> np.ndarray:
        return self.collision | self.empty


def _box_masks(qx, qy, qz, half_w, half_h, depth, fw: float, fl: float, approach: float):
    """(body, inner) point masks in gripper-local coordinates; numpy arrays or torch tensors, broadcasting."""
    in_z = abs(qz) < half_h
    in_outer_y = abs(qy) < half_w + fw
    finger_x = (qx > depth - fl) & (qx < depth)
    beside = (qy < -half_w) | (qy > half_w)
    bottom_x = (qx <= depth - fl) & (qx > depth - fl - fw)
    shift_x = (qx <= depth - fl - fw) & (qx > depth - fl - fw - approach)
    body = in_z & in_outer_y & ((finger_x & beside) | bottom_x | shift_x)
    return body, in_z & finger_x & ~beside


def _counts_dense(scene: torch.Tensor, g: torch.Tensor, fw, fl, approach, chunk_elems: int):
    """Every (grasp, point) pair, chunked: the accelerator's way (no tree, one big elementwise pass)."""
    n = g.shape[0]
    rot, t = g[:, COLS_ROTATION].reshape(n, 3, 3), g[:, COLS_TRANSLATION]
    count = torch.zeros(n, dtype=torch.int64, device=scene.device)
    inner = torch.zeros(n, dtype=torch.int64, device=scene.device)
    step = max(1, chunk_elems // max(1, scene.shape[0]))
    for a in range(0, n, step):
        b = min(n, a + step)
        local = torch.bmm(scene.unsqueeze(0) - t[a:b, None, :], rot[a:b])  # (g, P, 3): (p − t)ᵀR
        body, inn = _box_masks(local[..., 0], local[..., 1], local[..., 2], (g[a:b, COL_WIDTH] / 2)[:, None],
                               (g[a:b, COL_HEIGHT] / 2)[:, None], g[a:b, COL_DEPTH][:, None], fw, fl, approach)
        count[a:b] = body.sum(dim=1)
        inner[a:b] = inn.sum(dim=1)
    return count.cpu().numpy(), inner.cpu().numpy()


def _counts_tree(scene: np.ndarray, g: np.ndarray, fw, fl, approach, chunk_elems: int):
    """Only the points within each gripper's bounding sphere (KD-tree ball query): on a CPU this examines ~20x
    fewer pairs than the dense pass for a tabletop frame."""
    from scipy.spatial import cKDTree

    from modfl.grasp.gripper import count_gripper_points

    n = g.shape[0]
    rot, t = g[:, COLS_ROTATION].reshape(n, 3, 3), g[:, COLS_TRANSLATION]
    w, h, d = g[:, COL_WIDTH], g[:, COL_HEIGHT], g[:, COL_DEPTH]
    reach_x = np.maximum(np.abs(d), np.abs(d - fl - fw - approach))
    radius = np.sqrt(reach_x ** 2 + (w / 2 + fw) ** 2 + (h / 2) ** 2) * (1 + 1e-6) + 1e-9
    return count_gripper_points(
        cKDTree(scene), scene, rot, t, radius, max(1, chunk_elems // 1000),
        lambda local, gi: _box_masks(local[:, 0], local[:, 1], local[:, 2], w[gi] / 2, h[gi] / 2, d[gi], fw, fl,
                                     approach))


def detect_collisions(scene: torch.Tensor, grasps: np.ndarray | torch.Tensor, config: CollisionConfig = CollisionConfig(),
                      chunk_elems: int = 1 << 22, method: str = "auto") -> CollisionResult:
    """Check (G, 17) grasps against an already voxel-downsampled (P, 3) scene on the scene's device.

    ``method="auto"``: on a CPU the candidate points come from a KD-tree (``"tree"``, float64 as upstream's numpy);
    on an accelerator every pair is tested in chunks of about ``chunk_elems`` pairs (``"dense"``, in the scene's
    dtype). Both bound memory whatever the cloud size and give the same masks.
    """
    if method not in ("auto", "tree", "dense"):
        raise UserError(f"collision method {method!r} is unknown; use auto, tree or dense")
    g_np = grasps.detach().cpu().numpy() if isinstance(grasps, torch.Tensor) else np.asarray(grasps)
    n = g_np.shape[0]
    if n == 0:
        empty = np.zeros(0, dtype=bool)
        return CollisionResult(np.zeros(0), empty, empty.copy())
    fw, fl, s = config.finger_width, config.finger_length, config.voxel_size
    approach = max(config.approach_dist, fw)  # upstream: the shifting box is never thinner than a finger
    g64 = g_np.astype(np.float64)
    if method == "tree" or (method == "auto" and scene.device.type == "cpu"):
        count, inner = _counts_tree(scene.detach().numpy().astype(np.float64), g64, fw, fl, approach, chunk_elems)
    else:
        g = torch.as_tensor(g_np).to(device=scene.device, dtype=scene.dtype)
        count, inner = _counts_dense(scene, g, fw, fl, approach, chunk_elems)
    w, h = g64[:, COL_WIDTH], g64[:, COL_HEIGHT]
    volume = h * (2 * fl * fw + (w + 2 * fw) * fw + (w + 2 * fw) * approach) / s ** 3
    iou = count / (volume + 1e-6)
    collision = iou > config.collision_thresh if config.collision_thresh > 0 else np.zeros(n, dtype=bool)
    if config.empty_thresh > 0:
        inner_volume = h * fl * w / s ** 3
        ratio = np.divide(inner, inner_volume, out=np.zeros(n), where=inner_volume > 0)
        empty = ratio < config.empty_thresh
    else:
        empty = np.zeros(n, dtype=bool)
    return CollisionResult(iou, collision, empty)


def filter_collisions(points: np.ndarray | torch.Tensor, grasps: np.ndarray, config: CollisionConfig = CollisionConfig(),
                      device: str | torch.device = "cpu") -> tuple[np.ndarray, CollisionResult]:
    """(kept rows of ``grasps``, the per-grasp result) for a raw (M, 3) observed cloud in the grasps' frame."""
    scene = torch.as_tensor(points).to(device=device, dtype=torch.float32)
    scene = voxel_downsample(scene, config.voxel_size)
    res = detect_collisions(scene, grasps, config)
    return np.asarray(grasps)[~res.rejected], res
