"""Model-free collision filtering of predicted grasps against the observed cloud (graspnet-baseline's
``ModelFreeCollisionDetector`` semantics), vectorised in torch so it runs where the model runs (CPU or CUDA).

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
    p = points.to(torch.float64)
    lo = p.min(dim=0).values - voxel_size / 2
    keys = torch.floor((p - lo) / voxel_size).to(torch.int64)
    _, inverse = torch.unique(keys, dim=0, return_inverse=True)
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


def detect_collisions(scene: torch.Tensor, grasps: np.ndarray | torch.Tensor, config: CollisionConfig = CollisionConfig(),
                      chunk_elems: int = 1 << 22) -> CollisionResult:
    """Check (G, 17) grasps against an already voxel-downsampled (P, 3) scene on the scene's device.

    Grasps are processed in chunks of about ``chunk_elems`` (grasp, point) pairs so memory stays bounded
    whatever the cloud size.
    """
    device = scene.device
    g = torch.as_tensor(np.asarray(grasps) if not isinstance(grasps, torch.Tensor) else grasps)
    g = g.to(device=device, dtype=scene.dtype)
    n = g.shape[0]
    if n == 0:
        empty = np.zeros(0, dtype=bool)
        return CollisionResult(np.zeros(0), empty, empty.copy())
    fw, fl, s = config.finger_width, config.finger_length, config.voxel_size
    approach = max(config.approach_dist, fw)  # upstream: the shifting box is never thinner than a finger
    w, h, d = g[:, COL_WIDTH], g[:, COL_HEIGHT], g[:, COL_DEPTH]
    rot = g[:, COLS_ROTATION].reshape(n, 3, 3)
    t = g[:, COLS_TRANSLATION]
    count = torch.zeros(n, dtype=torch.int64, device=device)
    inner = torch.zeros(n, dtype=torch.int64, device=device)
    want_empty = config.empty_thresh > 0
    step = max(1, chunk_elems // max(1, scene.shape[0]))
    for a in range(0, n, step):
        b = min(n, a + step)
        local = torch.bmm(scene.unsqueeze(0) - t[a:b, None, :], rot[a:b])  # (g, P, 3): (p − t)ᵀR
        qx, qy, qz = local[..., 0], local[..., 1], local[..., 2]
        hw = (w[a:b] / 2)[:, None]
        dd = d[a:b][:, None]
        in_z = qz.abs() < (h[a:b] / 2)[:, None]
        in_outer_y = qy.abs() < hw + fw
        finger_x = (qx > dd - fl) & (qx < dd)
        beside = (qy < -hw) | (qy > hw)
        bottom_x = (qx <= dd - fl) & (qx > dd - fl - fw)
        shift_x = (qx <= dd - fl - fw) & (qx > dd - fl - fw - approach)
        body = in_z & in_outer_y & ((finger_x & beside) | bottom_x | shift_x)
        count[a:b] = body.sum(dim=1)
        if want_empty:
            inner[a:b] = (in_z & finger_x & ~beside).sum(dim=1)
    volume = h * (2 * fl * fw + (w + 2 * fw) * fw + (w + 2 * fw) * approach) / s ** 3
    iou = count.to(volume.dtype) / (volume + 1e-6)
    collision = iou > config.collision_thresh if config.collision_thresh > 0 else torch.zeros_like(iou, dtype=torch.bool)
    if want_empty:
        inner_volume = h * fl * w / s ** 3
        ratio = torch.where(inner_volume > 0, inner.to(volume.dtype) / inner_volume.clamp_min(1e-12),
                            torch.zeros_like(inner_volume))
        empty_mask = ratio < config.empty_thresh
    else:
        empty_mask = torch.zeros_like(collision)
    return CollisionResult(iou.cpu().numpy().astype(np.float64), collision.cpu().numpy(), empty_mask.cpu().numpy())


def filter_collisions(points: np.ndarray | torch.Tensor, grasps: np.ndarray, config: CollisionConfig = CollisionConfig(),
                      device: str | torch.device = "cpu") -> tuple[np.ndarray, CollisionResult]:
    """(kept rows of ``grasps``, the per-grasp result) for a raw (M, 3) observed cloud in the grasps' frame."""
    scene = torch.as_tensor(points).to(device=device, dtype=torch.float32)
    scene = voxel_downsample(scene, config.voxel_size)
    res = detect_collisions(scene, grasps, config)
    return np.asarray(grasps)[~res.rejected], res
