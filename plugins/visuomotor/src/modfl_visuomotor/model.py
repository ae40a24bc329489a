"""`visuomotor`: a small visuomotor policy - camera image + proprioception -> end-effector velocity and gripper command.

Five modules, in partition order (the `m` notation's indices):
  1 vision        conv -> BatchNorm -> conv -> BatchNorm -> spatial softmax (expected image position per feature
                  channel, as in deep visuomotor policies) -> linear; independent of the image size
  2 proprio       MLP on the end-effector position
  3 fusion        MLP on both embeddings, with dropout
  4 motion_head   velocity (in units of VMAX)
  5 gripper_head  close/open logit
Loss: MSE on the velocity in units of VMAX + binary cross-entropy on the gripper command.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from modfl.core.params import Param
from modfl.core.partition import ModulePartition
from modfl.core.plugins import ModelSpec
from modfl_visuomotor.scene import VMAX

MODULES = ("vision", "proprio", "fusion", "motion_head", "gripper_head")
PRESETS = {"tiny": {"channels": 8, "hidden": 32, "dropout": 0.1},
           "small": {"channels": 16, "hidden": 64, "dropout": 0.1}}
PROPRIO_DIM = 2


class SpatialSoftmax(nn.Module):
    """Per channel, the softmax-weighted mean pixel position (x, y in [-1, 1]); a learned temperature sharpens it."""

    def __init__(self):
        super().__init__()
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        b, c, h, w = f.shape
        p = torch.softmax(f.flatten(2) / self.log_temperature.exp(), dim=-1)      # (B, C, H*W)
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h, device=f.device), torch.linspace(-1, 1, w, device=f.device),
                                indexing="ij")
        ex = (p * xs.reshape(1, 1, -1)).sum(-1)
        ey = (p * ys.reshape(1, 1, -1)).sum(-1)
        return torch.cat([ex, ey], dim=1)                                            # (B, 2C)


class VisionEncoder(nn.Module):
    def __init__(self, channels: int, hidden: int):
        super().__init__()
        self.conv = nn.Sequential(nn.Conv2d(1, channels, 5, padding=2), nn.BatchNorm2d(channels), nn.ReLU(),
                                  nn.Conv2d(channels, channels, 3, padding=1), nn.BatchNorm2d(channels), nn.ReLU())
        self.keypoints = SpatialSoftmax()
        self.proj = nn.Sequential(nn.Linear(2 * channels, hidden), nn.ReLU())

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.proj(self.keypoints(self.conv(image)))


class VisuomotorPolicy(nn.Module):
    def __init__(self, channels: int = 8, hidden: int = 32, dropout: float = 0.1):
        super().__init__()
        self.vision = VisionEncoder(channels, hidden)
        self.proprio = nn.Sequential(nn.Linear(PROPRIO_DIM, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.fusion = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.ReLU(), nn.Dropout(dropout),
                                    nn.Linear(hidden, hidden), nn.ReLU())
        self.motion_head = nn.Linear(hidden, 2)
        self.gripper_head = nn.Linear(hidden, 1)

    def partition(self) -> ModulePartition:
        return ModulePartition.from_prefixes([(m, m + ".") for m in MODULES])

    def forward(self, image: torch.Tensor, proprio: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z = self.fusion(torch.cat([self.vision(image), self.proprio(proprio)], dim=1))
        return VMAX * self.motion_head(z), self.gripper_head(z).squeeze(-1)

    def training_loss(self, batch):
        action, grip_logit = self(batch["image"], batch["proprio"])
        mse = F.mse_loss(action / VMAX, batch["action"] / VMAX)
        bce = F.binary_cross_entropy_with_logits(grip_logit, batch["grip"])
        return mse + bce, {"action_mse": float(mse.detach()), "grip_bce": float(bce.detach())}

    def predict(self, batch):
        action, grip_logit = self(batch["image"], batch["proprio"])
        return {"action": action, "grip": (grip_logit > 0).to(torch.float32), "grip_logit": grip_logit}


def build(preset: str = "tiny", **knobs) -> VisuomotorPolicy:
    cfg = dict(PRESETS[preset])
    cfg.update({k: v for k, v in knobs.items() if v is not None})
    return VisuomotorPolicy(**cfg)


PLUGIN = ModelSpec(
    name="visuomotor",
    description="visuomotor reaching policy: vision/proprio/fusion/motion_head/gripper_head (example plugin)",
    factory=build,
    task="reach",
    presets=tuple(PRESETS),
    default_preset="tiny",
    params=(
        Param("channels", int, None, "vision feature channels (default from the preset)", min=1, nullable=True),
        Param("hidden", int, None, "embedding width (default from the preset)", min=1, nullable=True),
        Param("dropout", float, None, "dropout in the fusion module (default from the preset)", min=0.0, max=0.9,
              nullable=True),
    ),
)
