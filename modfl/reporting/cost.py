"""`modfl cost`: a dry-run communication estimate per method from a model's partition and the strategies' formulas.

Method names follow the paper: iso, t<tau> (FedAvg), m<digits> (static module set), a<zeta> (adaptive), or any strategy
plugin name with its defaults.
"""

from __future__ import annotations

import re
from typing import Sequence

from modfl.core import plugins
from modfl.core.partition import is_travelling
from modfl.core.strategy import StrategyContext
from modfl.errors import ConfigError

PAPER_METHODS = ("iso", "t1", "t2", "fedlama", "m1", "m14", "m35", "m45", "m135", "m235", "m245", "m2345", "a3", "a2")


def method_strategy(method: str):
    """(plugin name, params) for a method label."""
    if m := re.fullmatch(r"t(\d+)", method):
        return "fedavg", {"tau": int(m.group(1))}
    if m := re.fullmatch(r"a(\d+)", method):
        return "adaptive", {"zeta": int(m.group(1))}
    if m := re.fullmatch(r"m(\d+)", method):
        return "static", {"modules": m.group(1)}
    return method, {}


def context_for(model_name: str | None, preset: str | None, clients: int, rounds: int):
    from modfl.session import DEFAULT_MODEL
    mspec = plugins.load("models", model_name or DEFAULT_MODEL)
    preset = preset or mspec.default_preset
    if preset not in mspec.presets:
        raise ConfigError(f"unknown preset {preset!r}; known presets: {', '.join(mspec.presets)}")
    if clients < 1 or rounds < 0:
        raise ConfigError("--clients must be >= 1 and --rounds >= 0")
    model = mspec.factory(preset)
    part = model.partition()
    state = model.state_dict()
    part.validate(state.keys())
    key_module = {k: part.module_of(k) for k, v in state.items() if is_travelling(v)}
    key_bytes = {k: state[k].numel() * state[k].element_size() for k in key_module}
    module_bytes = {m: 0 for m in part.names}
    for k, b in key_bytes.items():
        module_bytes[key_module[k]] += b
    return StrategyContext(partition=part, module_bytes=module_bytes, key_bytes=key_bytes, key_module=key_module,
                           num_clients=clients, client_samples={c: 1 for c in range(clients)}, rounds=rounds,
                           local_epochs=1, seed=0, key_shapes={k: tuple(state[k].shape) for k in key_module})


def estimate_methods(model_name, preset, clients: int, rounds: int, methods: Sequence[str] | None) -> list[dict]:
    ctx = context_for(model_name, preset, clients, rounds)
    explicit = bool(methods)
    methods = list(methods) if methods else list(PAPER_METHODS)
    rows = []
    for method in methods:
        name, params = method_strategy(method)
        if name not in plugins.names("strategies"):
            if not explicit:
                continue  # e.g. fedlama when that plugin is not installed
        try:
            spec = plugins.load("strategies", name)
            strat = spec.factory(**params)
            strat.setup(ctx)
            est = strat.estimate_cost(ctx)
        except ConfigError as e:
            if explicit:
                raise
            rows.append({"method": method, "strategy": name, "bytes_low": None, "bytes_high": None, "gb_low": None,
                         "gb_high": None, "exact": False, "formula": "-", "note": f"n/a: {e}"})
            continue
        if est is None:
            rows.append({"method": method, "strategy": name, "bytes_low": None, "bytes_high": None, "gb_low": None,
                         "gb_high": None, "exact": False, "formula": "-", "note": "this strategy gives no estimate"})
            continue
        rows.append({"method": strat.label() if method == name else method, "strategy": name,
                     "bytes_low": est.low, "bytes_high": est.high, "gb_low": est.low / 1e9, "gb_high": est.high / 1e9,
                     "exact": est.exact, "formula": est.formula, "note": est.note})
    return rows
