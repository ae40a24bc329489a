"""EconomicGrasp model plugin: `build_model(preset, **knobs)`, `PRESETS`, `DESCRIPTION`."""

from __future__ import annotations

from modfl.errors import ConfigError

from .collate import collate
from .model import EconomicGrasp
from .presets import PRESETS

DESCRIPTION = "EconomicGrasp (ECCV 2024) grasp detector in pure torch; modules backbone, graspable, view, cy_group, grasp_head"


def build_model(preset: str = "tiny", **knobs) -> EconomicGrasp:
    """An EconomicGrasp network from a named preset, with any knob overridden (e.g. `num_seeds=512`)."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown EconomicGrasp preset {preset!r}; choose one of {', '.join(PRESETS)}")
    config = dict(PRESETS[preset])
    unknown = sorted(set(knobs) - set(config))
    if unknown:
        raise ConfigError(f"unknown EconomicGrasp knob(s) {', '.join(unknown)}; known: {', '.join(sorted(config))}")
    config.update(knobs)
    return EconomicGrasp(**config)


__all__ = ["DESCRIPTION", "PRESETS", "EconomicGrasp", "build_model", "collate"]
