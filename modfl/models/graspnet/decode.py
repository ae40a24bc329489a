"""graspnet-baseline's `pred_decode`: head outputs -> GraspNet's 17-float rows, one per seed predicted as object.

Per (seed, depth) the angle class is the argmax of the angle logits (angle = cls * pi / A); score, width and
tolerance are read at that class; the depth is the argmax of that score over the D depths (depth = (d+1) cm).
width = clamp(1.2 * pred, 0, 0.1); score = score * tolerance / 0.05; rotation from the approach -view and the angle;
height 0.02, object id -1. Row: [score, width, height, depth, R (9, row-major), t (3), obj_id].
"""

from __future__ import annotations

import math

import numpy as np
import torch

from modfl.models.geometry import viewpoint_to_matrix

GRASP_HEIGHT = 0.02
GRASP_MAX_WIDTH = 0.1
GRASP_MAX_TOLERANCE = 0.05


def decode_grasps(out: dict, num_angle: int = 12) -> list[np.ndarray]:
    rows = []
    b = out["grasp_score_pred"].shape[0]
    for i in range(b):
        score = out["grasp_score_pred"][i].float()                     # (A, Ns, D)
        angle_cls = out["grasp_angle_cls_pred"][i].argmax(dim=0)       # (Ns, D)
        pick = angle_cls.unsqueeze(0)
        score = torch.gather(score, 0, pick).squeeze(0)
        width = 1.2 * torch.gather(out["grasp_width_pred"][i].float(), 0, pick).squeeze(0)
        tol = torch.gather(out["grasp_tolerance_pred"][i].float(), 0, pick).squeeze(0)
        depth_cls = score.argmax(dim=1, keepdim=True)                  # (Ns, 1)
        score = torch.gather(score, 1, depth_cls).squeeze(1)
        width = torch.gather(width, 1, depth_cls).squeeze(1)
        tol = torch.gather(tol, 1, depth_cls).squeeze(1)
        angle = torch.gather(angle_cls, 1, depth_cls).squeeze(1).float() * (math.pi / num_angle)
        depth = (depth_cls.squeeze(1).float() + 1.0) * 0.01
        keep = out["objectness_score"][i].argmax(dim=0) == 1
        score = score * tol / GRASP_MAX_TOLERANCE
        width = torch.clamp(width, 0.0, GRASP_MAX_WIDTH)
        rot = viewpoint_to_matrix(-out["grasp_top_view_xyz"][i].float(), angle)   # (Ns, 3, 3)
        centre = out["fp2_xyz"][i].float()
        n = score.shape[0]
        row = torch.cat([score[:, None], width[:, None], torch.full((n, 1), GRASP_HEIGHT, device=score.device), depth[:, None],
                         rot.reshape(n, 9), centre, torch.full((n, 1), -1.0, device=score.device)], dim=1)[keep]
        rows.append(row.detach().cpu().numpy().astype(np.float32))
    return rows
