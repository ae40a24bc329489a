"""A model plugin's configuration from a named preset with knobs overridden: the steps the GPD models share."""

from __future__ import annotations

from typing import Any, Mapping

from modfl.errors import ConfigError


def preset_config(model: str, presets: Mapping[str, Mapping[str, Any]], preset: str,
                  knobs: Mapping[str, Any]) -> dict[str, Any]:
    """`presets[preset]` with `knobs` overridden; an unknown preset or knob is a ConfigError naming the known ones
    (`model` names the model in the message)."""
    if preset not in presets:
        raise ConfigError(f"unknown {model} preset {preset!r}; choose one of {', '.join(presets)}")
    config = dict(presets[preset])
    unknown = sorted(set(knobs) - set(config))
    if unknown:
        raise ConfigError(f"unknown {model} knob(s) {', '.join(unknown)}; known: {', '.join(sorted(config))}")
    config.update(knobs)
    return config
