"""graspnet-baseline model plugin: `build_model(preset, **knobs)`, `PRESETS`, `DESCRIPTION`."""

from __future__ import annotations

from modfl.errors import ConfigError

from .collate import collate
from .model import GraspNet
from .presets import PRESETS

DESCRIPTION = ("GraspNet-baseline (CVPR 2020) grasp detector in pure torch; modules backbone, approach, crop, "
               "operation, tolerance")


def build_model(preset: str = "tiny", **knobs) -> GraspNet:
    """A graspnet-baseline network from a named preset, with any knob overridden (e.g. `num_points=8000`)."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown graspnet preset {preset!r}; choose one of {', '.join(PRESETS)}")
    config = dict(PRESETS[preset])
    unknown = sorted(set(knobs) - set(config))
    if unknown:
        raise ConfigError(f"unknown graspnet knob(s) {', '.join(unknown)}; known: {', '.join(sorted(config))}")
    config.update(knobs)
    return GraspNet(**config)


__all__ = ["DESCRIPTION", "PRESETS", "GraspNet", "build_model", "collate"]
