"""graspnet-baseline's losses (upstream `models/loss.py`), with its weights and thresholds.

total = objectness + view + 0.2 * (score + angle + width + tolerance)

| term       | form                                                                          |
|------------|-------------------------------------------------------------------------------|
| objectness | CE over 2 classes at the seeds (label gathered at `fp2_inds`)                  |
| view       | MSE(view_score, view label), mean over seeds with a positive objectness label  |
| score      | Huber(δ=1) of the predicted score at the target angle vs the target score      |
| angle      | CE over the A angle classes, target = argmax_A of the score label              |
| width      | Huber((pred - gt) / 0.1) at the target angle                                   |
| tolerance  | Huber((pred - gt) / 0.05) at the target angle                                  |

The four grasp terms are masked means over (seed, depth) with objectness and target score > 0.1 (sum / (count +
1e-6), as upstream, so an empty mask gives an exact 0 still attached to the graph).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .labels import GraspTargets

GRASP_MAX_WIDTH = 0.1
GRASP_MAX_TOLERANCE = 0.05
THRESH_GOOD = 0.7
THRESH_BAD = 0.1
STAGE2_WEIGHT = 0.2


def _huber(x: torch.Tensor) -> torch.Tensor:
    return F.huber_loss(x, torch.zeros_like(x), reduction="none", delta=1.0)


def _masked_mean(loss: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask.to(loss.dtype)
    return (loss * m).sum() / (m.sum() + 1e-6)


def graspnet_losses(out: dict, objectness_label: torch.Tensor, t: GraspTargets) -> tuple[torch.Tensor, dict]:
    """Total loss and its unweighted terms; `objectness_label` is (B, Ns) at the seeds."""
    obj_loss = F.cross_entropy(out["objectness_score"], objectness_label)
    seed_mask = objectness_label > 0
    view_err = (out["view_score"] - t.view_label) ** 2
    if bool(seed_mask.any()):
        view_loss = view_err[seed_mask].mean()
    else:
        view_loss = view_err.sum() * 0.0
    target_angle = t.score.argmax(dim=2)                                     # (B, Ns, D)
    target_score = torch.gather(t.score, 2, target_angle.unsqueeze(2)).squeeze(2)
    target_width = torch.gather(t.width, 2, target_angle.unsqueeze(2)).squeeze(2)
    target_tol = torch.gather(t.tolerance, 2, target_angle.unsqueeze(2)).squeeze(2)
    mask = seed_mask.unsqueeze(-1) & (target_score > THRESH_BAD)

    def at_target(pred: torch.Tensor) -> torch.Tensor:                      # (B, A, Ns, D) -> (B, Ns, D)
        return torch.gather(pred, 1, target_angle.unsqueeze(1)).squeeze(1)

    score_loss = _masked_mean(_huber(at_target(out["grasp_score_pred"]) - target_score), mask)
    angle_loss = _masked_mean(F.cross_entropy(out["grasp_angle_cls_pred"], target_angle, reduction="none"), mask)
    width_loss = _masked_mean(_huber((at_target(out["grasp_width_pred"]) - target_width) / GRASP_MAX_WIDTH), mask)
    tol_loss = _masked_mean(_huber((at_target(out["grasp_tolerance_pred"]) - target_tol) / GRASP_MAX_TOLERANCE), mask)
    total = obj_loss + view_loss + STAGE2_WEIGHT * (score_loss + angle_loss + width_loss + tol_loss)
    terms = dict(objectness=obj_loss, view=view_loss, score=score_loss, angle=angle_loss, width=width_loss,
                 tolerance=tol_loss)
    return total, terms | {"_grasp_mask": mask, "_target_angle": target_angle}
