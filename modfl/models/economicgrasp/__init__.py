"""EconomicGrasp model plugin: `build_model(preset, **knobs)`, `PRESETS`, `DESCRIPTION`."""

from __future__ import annotations

from modfl.models.presets import preset_config

from .collate import collate
from .model import EconomicGrasp
from .presets import PRESETS

DESCRIPTION = "EconomicGrasp (ECCV 2024) grasp detector in pure torch; modules backbone, graspable, view, cy_group, grasp_head"


def build_model(preset: str = "tiny", **knobs) -> EconomicGrasp:
    """An EconomicGrasp network from a named preset, with any knob overridden (e.g. `num_seeds=512`)."""
    return EconomicGrasp(**preset_config("EconomicGrasp", PRESETS, preset, knobs))


__all__ = ["DESCRIPTION", "PRESETS", "EconomicGrasp", "build_model", "collate"]
