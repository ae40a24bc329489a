"""`modfl cost`: a dry-run communication estimate per method from a model's partition and the strategies' formulas.

Method names follow the paper: iso, t<tau> (FedAvg), m<digits> (static module set), a<zeta> (adaptive), or any strategy
plugin name with its defaults. Without methods, every installed strategy contributes the labels its spec lists
(`StrategySpec.labels`), strategies in ascending `StrategySpec.rank`, ties by name.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Sequence

from modfl.core import plugins
from modfl.core.params import resolve_params
from modfl.core.codecspec import parse_codecs
from modfl.core.plan import build_context
from modfl.core.strategy import CostEstimate
from modfl.core.runparams import DEFAULT_MODEL, check_preset
from modfl.errors import ConfigError, UserError



def default_methods() -> list[str]:
    """The labels `modfl cost` estimates when none are named: each installed strategy's `labels`, strategies in
    ascending `rank` then by name (a strategy that fails to load contributes none; `modfl plugins` reports it)."""
    specs = []
    for name in plugins.names("strategies"):
        try:
            specs.append(plugins.load("strategies", name))
        except UserError:
            continue
    specs.sort(key=lambda spec: (spec.rank, spec.name))
    return list(dict.fromkeys(label for spec in specs for label in spec.labels))


def method_strategy(method: str):
    """(plugin name, params) for a method label: a strategy's own name, or a label its spec parses (`parse_label`:
    fedavg reads t<tau>, adaptive a<zeta>, static m<digits>)."""
    if method in plugins.names("strategies"):
        return method, {}
    for name in plugins.names("strategies"):
        try:
            spec = plugins.load("strategies", name)
        except UserError:
            continue                      # a broken plugin parses nothing; `modfl plugins` reports it
        if spec.parse_label is not None:
            params = spec.parse_label(method)
            if params is not None:
                return name, dict(params)
    return method, {}


def context_for(model_name: str | None, preset: str | None, clients: int, rounds: int, seed: int = 0,
                with_state: bool = False):
    mspec = plugins.load("models", model_name or DEFAULT_MODEL)
    preset = check_preset(mspec, preset)
    if clients < 1 or rounds < 0:
        raise ConfigError("--clients must be >= 1 and --rounds >= 0")
    model = mspec.factory(preset)
    # the estimates are closed forms in n; sample counts only weight the mean, so 1 per client is as good as any
    ctx = build_context(model.partition(), model.state_dict(), clients, _UnitSamples(clients), rounds, 1, seed)
    return (ctx, model.state_dict()) if with_state else ctx


class _UnitSamples(Mapping):
    """{client: 1} for every client without materialising n entries (a dry run may ask for a huge n)."""

    def __init__(self, n: int):
        self.n = n

    def __getitem__(self, c):
        if isinstance(c, bool) or not isinstance(c, int) or not 0 <= c < self.n:
            raise KeyError(c)
        return 1

    def __iter__(self):
        return iter(range(self.n))

    def __len__(self):
        return self.n


def estimate_methods(model_name, preset, clients: int, rounds: int, methods: Sequence[str] | None,
                     options: Mapping[str, object] | None = None, seed: int = 0,
                     codec: Mapping[str, str] | None = None, privacy=None) -> list[dict]:
    """One row per method. `options` are strategy parameters as `modfl train` takes them (`--phi 3`): each method
    gets those its strategy declares, and an option no method's strategy declares is an error. `codec`: a `[codec]`
    table (up, down, policy); then each row is the billed bytes of a run with those codecs (`codec_cost`).
    `privacy`: a `PrivacySpec`; then each row also has the run's Gaussian releases (`dp_releases`, `privacy_cost`)."""
    ctx, state = context_for(model_name, preset, clients, rounds, seed, with_state=True)
    codecs = parse_codecs(codec, ctx.modules) if codec else None
    codecs = codecs if codecs is not None and codecs.active else None
    explicit = bool(methods)
    methods = list(methods) if methods else default_methods()
    options = dict(options or {})
    used: set[str] = set()
    rows = []
    for method in methods:
        name, params = method_strategy(method)
        if name not in plugins.names("strategies"):
            if not explicit:
                continue  # e.g. fedlama when that plugin is not installed
        try:
            spec = plugins.load("strategies", name)
            declared = {p.name for p in spec.params}
            mine = {k: v for k, v in options.items() if k in declared}
            used |= set(mine)
            params = resolve_params(spec.params, {**mine, **params}, f"strategy {name}")
            strat = spec.factory(**params)
            strat.setup(ctx)
            est = strat.estimate_cost(ctx)
            if codecs is not None and est is not None:
                est = _with_codecs(spec, params, ctx, state, codecs, est)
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
        if privacy is not None and privacy.active:
            from modfl.reporting.privacy_cost import planned_releases
            fresh = spec.factory(**params)
            fresh.setup(ctx)
            rows[-1]["dp_releases"] = planned_releases(fresh, ctx, state, privacy)
    unused = sorted(set(options) - used)
    if unused:
        raise ConfigError(f"unknown option(s) {', '.join('--' + k.replace('_', '-') for k in unused)} for the methods "
                          f"{', '.join(methods)}; see modfl train --strategy NAME --help for a strategy's options")
    return rows


def _with_codecs(spec, params, ctx, state, codecs, est: CostEstimate) -> CostEstimate:
    """The estimate with codecs, by simulation (`codec_cost`): exact where the plan is fixed, the S_m bounds for a
    strategy that selects on S_m, else the strategy's own bounds scaled by the codecs' ratio (approximate)."""
    from modfl.core.codec import Codecs
    from modfl.reporting.codec_cost import simulate_bytes

    def run(cheap_first: bool, with_codecs=codecs, asked=None) -> int:
        strat = spec.factory(**params)
        strat.setup(ctx)
        return simulate_bytes(strat, ctx, state, with_codecs, cheap_first, asked)
    what = f"simulated plan, codecs {codecs.up.spec() or 'none'} up / {codecs.down.spec() or 'none'} down"
    asked: list = []
    low = run(True, asked=asked)
    if est.exact:
        return CostEstimate(low, low, True, what, est.note)
    if asked:
        high = run(False)
        low, high = min(low, high), max(low, high)
        return CostEstimate(low, high, low == high, what, (est.note + "; " if est.note else "")
                            + "bounds: S_m ordered to pick the cheapest, then the dearest modules")
    raw = run(True, Codecs()) or 1
    return CostEstimate(int(est.low * low / raw), int(-(-est.high * low // raw)), False, what,
                        (est.note + "; " if est.note else "") + "approximate: the strategy's own bounds times the "
                        "codecs' byte ratio on one simulated plan (it adapts on what training shows)")
