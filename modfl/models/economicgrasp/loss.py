"""EconomicGrasp training losses and their weights (upstream `loss_economicgrasp.py`).

| term       | form                                                      | weight |
|------------|-----------------------------------------------------------|--------|
| objectness | CE over 2 classes, all points                             | 1      |
| graspness  | SmoothL1 on points whose objectness label is 1            | 10     |
| view       | SmoothL1(view_score, scene view graspness), all seeds     | 100    |
| angle      | CE over num_angle + 1 classes, valid seeds                | 1      |
| depth      | CE over num_depth + 1 classes, valid seeds                | 1      |
| score      | CE over 6 bins, class floor(10 s / 2), valid seeds        | 1      |
| width      | SmoothL1(pred, 10 * width), valid seeds                   | 10     |

A masked term with nothing to average over contributes an exact zero (still attached to the graph), as upstream does
for the seed terms; upstream's graspness term would be NaN for a scene without object points, here it is zero too.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .labels import SeedTargets

LOSS_WEIGHTS = dict(objectness=1.0, graspness=10.0, view=100.0, angle=1.0, depth=1.0, score=1.0, width=10.0)
NUM_SCORE_BINS = 6


def score_class(score: torch.Tensor) -> torch.Tensor:
    """Score bin of s in {0, 0.1, ..., 1.0}: floor(10 s / 2).

    Upstream truncates the float product (`(s * 10 / 2).long()`); rounding 10 s first gives the same classes for the
    one-decimal scores the labels hold and is immune to float32 error (e.g. 0.6 * 10 = 5.9999...).
    """
    return torch.div(torch.round(score * 10).long(), 2, rounding_mode="floor").clamp(0, NUM_SCORE_BINS - 1)


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    if bool(mask.any()):
        return values[mask].mean()
    return values.sum() * 0.0


def economic_losses(out: dict, objectness_label: torch.Tensor, graspness_label: torch.Tensor,
                    targets: SeedTargets) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Weighted total loss and the unweighted terms."""
    terms = {}
    terms["objectness"] = F.cross_entropy(out["objectness_score"], objectness_label)
    g = F.smooth_l1_loss(out["graspness_score"], graspness_label, reduction="none")
    terms["graspness"] = _masked_mean(g, objectness_label.bool())
    terms["view"] = F.smooth_l1_loss(out["view_score"], targets.view_graspness)
    valid = targets.valid
    terms["angle"] = _masked_mean(F.cross_entropy(out["grasp_angle_pred"], targets.angle, reduction="none"), valid)
    terms["depth"] = _masked_mean(F.cross_entropy(out["grasp_depth_pred"], targets.depth, reduction="none"), valid)
    terms["score"] = _masked_mean(
        F.cross_entropy(out["grasp_score_pred"], score_class(targets.score), reduction="none"), valid)
    terms["width"] = _masked_mean(
        F.smooth_l1_loss(out["grasp_width_pred"], targets.width * 10.0, reduction="none"), valid)
    total = sum(LOSS_WEIGHTS[k] * v for k, v in terms.items())
    return total, terms
