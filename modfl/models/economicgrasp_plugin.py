"""Registry entry of the EconomicGrasp model (the model itself lives in `modfl.models.economicgrasp`)."""

from __future__ import annotations

from modfl.core.params import Param
from modfl.core.plugins import ModelSpec


def build(preset: str = "tiny", **knobs):
    from modfl.models.economicgrasp import build_model
    return build_model(preset, **{k: v for k, v in knobs.items() if v is not None})


def _collate(samples):
    from modfl.models.economicgrasp.collate import collate
    return collate(samples)


def _hints(model) -> dict:
    return {"num_points": int(model.num_points)}


PLUGIN = ModelSpec(
    name="economicgrasp",
    description="EconomicGrasp (ECCV 2024) in pure torch: backbone, graspable, view, cy_group, grasp_head",
    factory=build,
    task="gpd",
    presets=("tiny", "paper", "official"),
    default_preset="tiny",
    params=(
        Param("num_points", int, None, "points per cloud (default from the preset)", min=1, nullable=True),
        Param("num_seeds", int, None, "FPS seeds per scene (default from the preset)", min=1, nullable=True),
        # upstream matches seeds to label points within 5 mm, right for GraspNet-1B's dense labels; the synthetic
        # benchmark's label points are 1-1.4 cm apart, where 5 mm leaves ~1% of seeds supervised
        Param("label_distance", float, 0.01, "seed-to-label-point matching radius in m (upstream 0.005 for the real "
              "GraspNet-1B labels; 0.01 for the synthetic benchmark)", min=0.0),
        Param("score_decode", str, None, "grasp score decode: softmax (paper) or raw (official code)",
              choices=("softmax", "raw"), nullable=True),
    ),
    task_hints=_hints,
    collate=_collate,
)
