"""Registry entry of the graspnet-baseline model (the model itself lives in `modfl.models.graspnet`)."""

from __future__ import annotations

from modfl.core.params import Param
from modfl.core.plugins import ModelSpec


def build(preset: str = "tiny", **knobs):
    from modfl.models.graspnet import build_model
    return build_model(preset, **{k: v for k, v in knobs.items() if v is not None})


def _collate(samples):
    from modfl.models.graspnet.collate import collate
    return collate(samples)


def _hints(model) -> dict:
    # the reader must produce graspnet-baseline's per-object grasp labels (mu, offsets, tolerance), not the
    # EconomicGrasp ones
    return {"num_points": int(model.num_points), "label_format": "graspnet"}


PLUGIN = ModelSpec(
    name="graspnet",
    description="GraspNet-baseline (CVPR 2020) in pure torch: backbone, approach, crop, operation, tolerance",
    factory=build,
    task="gpd",
    presets=("tiny", "official"),
    default_preset="tiny",
    params=(
        Param("num_points", int, None, "points per cloud (default from the preset)", min=1, nullable=True),
    ),
    task_hints=_hints,
    collate=_collate,
)
