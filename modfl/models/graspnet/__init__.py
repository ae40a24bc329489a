"""graspnet-baseline model plugin: `build_model(preset, **knobs)`, `PRESETS`, `DESCRIPTION`."""

from __future__ import annotations

from modfl.models.presets import preset_config

from .collate import collate
from .model import GraspNet
from .presets import PRESETS

DESCRIPTION = ("GraspNet-baseline (CVPR 2020) grasp detector in pure torch; modules backbone, approach, crop, "
               "operation, tolerance")


def build_model(preset: str = "tiny", **knobs) -> GraspNet:
    """A graspnet-baseline network from a named preset, with any knob overridden (e.g. `num_points=8000`)."""
    return GraspNet(**preset_config("graspnet", PRESETS, preset, knobs))


__all__ = ["DESCRIPTION", "PRESETS", "GraspNet", "build_model", "collate"]
