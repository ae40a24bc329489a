"""Decode head outputs into GraspNet's 17-float grasp rows (upstream `pred_decode`).

Row layout: [score, width, height, depth, R (9, row-major), t (3), object_id]; one row per seed.
- score: expected value of the 6 score bins [0, .2, .4, .6, .8, 1]. `score_decode="softmax"` (our default) weights
  them by softmax probabilities, which is the paper's "composite score"; `"raw"` weights them by the raw logits,
  which is what the official code does (no softmax anywhere) and reproduces its numbers exactly.
- angle = argmax(angle logits) * pi / num_angle; depth = (argmax(depth logits) + 1) * 0.01. As upstream, the
  "no label" classes are not masked and may win.
- width = clamp(1.2 * pred / 10, 0, 0.1); approach = -(chosen view); height 0.02; object id -1.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from modfl.models.geometry import viewpoint_to_matrix

SCORE_BIN_VALUES = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
GRASP_HEIGHT = 0.02
MAX_GRASP_WIDTH = 0.1


def decode_grasps(out: dict, num_angle: int = 12, score_decode: str = "softmax") -> list[np.ndarray]:
    """List (one per scene) of (M, 17) float32 arrays in the camera frame."""
    if score_decode not in ("softmax", "raw"):
        raise ValueError(f"score_decode must be 'softmax' or 'raw', got {score_decode!r}")
    logits = out["grasp_score_pred"].float()  # (B, 6, M)
    weights = torch.softmax(logits, dim=1) if score_decode == "softmax" else logits
    bins = torch.tensor(SCORE_BIN_VALUES, dtype=logits.dtype, device=logits.device).view(1, -1, 1)
    score = (weights * bins).sum(dim=1)  # (B, M)
    angle = out["grasp_angle_pred"].argmax(dim=1).to(logits.dtype) * (math.pi / num_angle)
    depth = (out["grasp_depth_pred"].argmax(dim=1) + 1).to(logits.dtype) * 0.01
    width = torch.clamp(1.2 * out["grasp_width_pred"].float() / 10.0, 0.0, MAX_GRASP_WIDTH)
    rot = viewpoint_to_matrix(-out["grasp_top_view_xyz"].float(), angle)  # (B, M, 3, 3)
    center = out["xyz_graspable"].float()
    b, m = score.shape
    height = torch.full_like(score, GRASP_HEIGHT)
    obj = torch.full_like(score, -1.0)
    rows = torch.cat([score[..., None], width[..., None], height[..., None], depth[..., None],
                      rot.reshape(b, m, 9), center, obj[..., None]], dim=-1)
    return [r.detach().cpu().numpy().astype(np.float32) for r in rows]
