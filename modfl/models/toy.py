"""`toy`: a small five-module reference model (seconds per run on CPU) for tests, examples and plugin authors.

It has the shape of a multi-module robot model: an encoder with BatchNorm, a context branch, a fusion layer with dropout
and two heads (classification and regression), so the partition exercises buffers (BatchNorm running stats and the
integer `num_batches_tracked`), frozen-mode rules and multi-head losses. Modules, in partition order:
1 encoder, 2 context, 3 fusion, 4 cls_head, 5 reg_head.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from modfl.core.params import Param
from modfl.core.partition import ModulePartition
from modfl.core.plugins import ModelSpec

IN_DIM, N_CLASSES, REG_DIM = 16, 4, 2
PRESETS = {"tiny": {"hidden": 32, "dropout": 0.1}, "small": {"hidden": 128, "dropout": 0.1}}


class ToyNet(nn.Module):
    def __init__(self, hidden: int = 32, dropout: float = 0.1):
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(IN_DIM, hidden), nn.BatchNorm1d(hidden), nn.ReLU())
        self.context = nn.Sequential(nn.Linear(hidden, hidden), nn.BatchNorm1d(hidden), nn.Tanh())
        self.fusion = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.ReLU(), nn.Dropout(dropout))
        self.cls_head = nn.Linear(hidden, N_CLASSES)
        self.reg_head = nn.Linear(hidden, REG_DIM)

    def partition(self) -> ModulePartition:
        return ModulePartition.from_prefixes([(n, n + ".") for n in
                                              ("encoder", "context", "fusion", "cls_head", "reg_head")])

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.encoder(x)
        f = self.fusion(torch.cat([h, self.context(h)], dim=1))
        return self.cls_head(f), self.reg_head(f)

    def training_loss(self, batch):
        logits, reg = self(batch["x"])
        ce = F.cross_entropy(logits, batch["y"])
        mse = F.mse_loss(reg, batch["r"])
        return ce + mse, {"ce": float(ce.detach()), "mse": float(mse.detach())}

    def predict(self, batch):
        logits, reg = self(batch["x"])
        return {"label": logits.argmax(1), "reg": reg}


def build(preset: str = "tiny", **knobs) -> ToyNet:
    cfg = dict(PRESETS[preset])
    cfg.update({k: v for k, v in knobs.items() if v is not None})
    return ToyNet(**cfg)


PLUGIN = ModelSpec(
    name="toy",
    description="five-module reference model (encoder/context/fusion/cls_head/reg_head) for tests and examples",
    factory=build,
    task="toy",
    presets=tuple(PRESETS),
    default_preset="tiny",
    params=(
        Param("hidden", int, None, "hidden width (default from the preset)", min=1, nullable=True),
        Param("dropout", float, None, "dropout in the fusion module (default from the preset)", min=0.0, max=0.9,
              nullable=True),
    ),
)
