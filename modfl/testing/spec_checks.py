"""Spec objects: what an entry point resolves to must be complete and self-consistent."""

from __future__ import annotations

from typing import Any

from modfl.core.params import Param
from modfl.core.plugins import (AggregatorSpec, CodecSpec, ModelSpec, ObserverSpec, StrategySpec, TaskSpec,
                                TransportSpec)
from modfl.errors import UserError
from modfl.testing.violation import Findings

_SPECS = (StrategySpec, ModelSpec, TaskSpec, TransportSpec, CodecSpec, AggregatorSpec, ObserverSpec)


def check_spec(spec: Any) -> None:
    """Name, description, factory and declared parameters of any spec (StrategySpec, ModelSpec, TaskSpec, ...).

    Finds: a non-spec object; names that are not short lowercase words; an empty description; a factory that is not
    callable; Params that are not modfl.core.params.Param, repeat a name, shadow a run option (seed, rounds, ...), or
    whose default does not pass their own validation; for models, an empty preset list or a default preset outside it.
    """
    f = Findings(f"plugin spec {getattr(spec, 'name', spec)!r}")
    if not isinstance(spec, _SPECS):
        f.add(f"the entry point must resolve to one of {', '.join(s.__name__ for s in _SPECS)} from "
              f"modfl.core.plugins, not {type(spec).__name__}")
        f.raise_if_any()
    import re
    if not isinstance(spec.name, str) or not re.fullmatch(r"[a-z][a-z0-9_-]*", spec.name):
        f.add(f"name {spec.name!r} should be a short lowercase word (letters, digits, - and _): users type it")
    if not isinstance(spec.description, str) or not spec.description.strip():
        f.add("description is empty; `modfl plugins` shows it as the one-line summary")
    if not callable(spec.factory):
        f.add(f"factory {spec.factory!r} is not callable")
    _check_params(getattr(spec, "params", ()), f)
    if isinstance(spec, ModelSpec):
        if not spec.presets or not all(isinstance(p, str) and p for p in spec.presets):
            f.add(f"presets {spec.presets!r} must be a non-empty tuple of names")
        elif spec.default_preset not in spec.presets:
            f.add(f"default_preset {spec.default_preset!r} is not one of presets {spec.presets!r}")
        if not isinstance(spec.task, str) or not spec.task:
            f.add("task must name the task plugin this model serves (e.g. 'toy')")
    f.raise_if_any()


def _check_params(params, f: Findings) -> None:
    from modfl.core.runparams import RUN_PARAMS
    run_names = {p.name for p in RUN_PARAMS} | {"name", "preset", "model", "strategy", "config", "resume"}
    if not isinstance(params, tuple):
        f.add(f"params must be a tuple of Param, not {type(params).__name__}")
        return
    seen = set()
    for p in params:
        if not isinstance(p, Param):
            f.add(f"params holds {p!r}; declare each option as modfl.core.params.Param")
            continue
        if p.name in seen:
            f.add(f"parameter {p.name!r} is declared twice")
        seen.add(p.name)
        if p.name in run_names:
            f.add(f"parameter {p.name!r} clashes with the run option --{p.name.replace('_', '-')}; rename it")
        if p.default is not None or not p.nullable:
            try:
                p.coerce(p.default, f"parameter {p.name}")
            except UserError as e:
                f.add(f"default of parameter {p.name!r} fails its own validation: {e}")
