"""Plugin specs and the entry-point registry (docs/plugins.md, docs/architecture.md "Plugins").

Every strategy, model, task and transport - built-in or third-party - is found through an entry point in one of the
groups below and resolves to a small spec object, type-checked when loaded. Loading is lazy: listing names reads only
package metadata; a plugin's module is imported when it is asked for. `MODFL_DISABLE_PLUGIN_AUTOLOAD=1` restricts the
registry to modfl's own distribution (third-party plugins are not even listed).
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
import traceback
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any, Callable

from modfl.core.params import Configurable, Param
from modfl.core.vocabulary import Vocabulary
from modfl.errors import PluginError

GROUPS = {
    "strategies": "modfl.strategies",
    "models": "modfl.models",
    "tasks": "modfl.tasks",
    "transports": "modfl.transports",
    "codecs": "modfl.codecs",
    "aggregators": "modfl.aggregators",
    "observers": "modfl.observers",
    "commands": "modfl.commands",
}
BUILTIN_DIST = "modfl"


def _derive_params(spec) -> None:
    """A spec whose factory (or `config`) is a `Configurable` class takes its parameters from the class's knobs, so
    they are declared once; an explicit `params` tuple is for plugins that declare them by hand."""
    source = getattr(spec, "config", None) or spec.factory
    if not spec.params and isinstance(source, type) and issubclass(source, Configurable):
        object.__setattr__(spec, "params", source.declared_params())


@dataclass(frozen=True)
class StrategySpec:
    name: str
    description: str
    factory: Callable[..., Any]                 # factory(**params) -> Strategy
    params: tuple[Param, ...] = ()
    #: parses a paper-style method label ("t2", "a3", "m35") into this strategy's parameters, or None if it is not
    #: one of this strategy's labels (`modfl cost` and experiment suites use it)
    parse_label: Callable[[str], dict | None] | None = None
    #: the paper labels this strategy contributes to `modfl cost`'s default method list, in the order shown; each must
    #: be this strategy's name or parse with `parse_label`. () contributes none (the strategy is still estimated when
    #: named with --strategy)
    labels: tuple[str, ...] = ()
    #: where `labels` sit in that list: strategies in ascending rank, ties by name (built-ins: iso 10, fedavg 20,
    #: fedlama 30, static 40, adaptive 50, the order of the paper's Table I)
    rank: int = 100

    def __post_init__(self):
        _derive_params(self)
        unread = [lb for lb in self.labels
                  if lb != self.name and (self.parse_label is None or self.parse_label(lb) is None)]
        if unread:
            raise TypeError(f"StrategySpec {self.name!r}: labels {', '.join(unread)} are neither its name nor read by "
                            "its parse_label")


@dataclass(frozen=True)
class ModelSpec:
    name: str
    description: str
    factory: Callable[..., Any]                 # factory(preset, **knobs) -> nn.Module with partition()/training_loss()/predict()
    task: str                                   # name of the task plugin it serves
    presets: tuple[str, ...] = ("default",)
    default_preset: str = "default"
    params: tuple[Param, ...] = ()
    #: facts the task needs from the built model (e.g. EconomicGrasp's points per cloud), passed to the task factory
    #: as `hints=` when the task factory accepts that argument
    task_hints: Callable[[Any], dict] | None = None
    #: collate(list of samples) -> batch for this model's training_loss; None: the task's own collate. It belongs to
    #: the model because the batch layout is what the model reads (a second GPD model brings its own).
    collate: Callable[[list], Any] | None = None
    #: a `Configurable` class whose knobs are the model's parameters (then `params` is derived from it)
    config: type | None = None

    def __post_init__(self):
        _derive_params(self)


@dataclass(frozen=True)
class TaskSpec:
    name: str
    description: str
    factory: Callable[..., Any]                 # factory(num_clients, seed, **knobs) -> Task
    params: tuple[Param, ...] = ()
    #: run options this task's data suggests (e.g. how many clients its default data supports); the user's flags and
    #: config file still win
    run_defaults: dict = field(default_factory=dict)
    config: type | None = None
    #: precheck(**knobs) raises a UserError for what the task can tell is wrong from its knobs alone (e.g. a data
    #: root that lacks files); called before the run directory is made and before any data is generated or read
    precheck: Callable[..., None] | None = None
    #: the task's vocabulary (`modfl.core.vocabulary`): its evaluation splits in table order, its headline metric and
    #: the split that ranks methods (None: the last split). Not given: read from the `config` class (or a factory
    #: that is a class), i.e. the Task's own `splits`, `primary_metric` and `summary_split` attributes. Reports read
    #: it from a run's summary.json; this is their fallback for runs that have none (unfinished, or older).
    splits: tuple[str, ...] = ()
    primary_metric: str = ""
    summary_split: str | None = None

    def __post_init__(self):
        _derive_params(self)
        source = self.config or self.factory
        declared = Vocabulary.of(source) if isinstance(source, type) and not self.primary_metric else None
        if declared is not None:
            object.__setattr__(self, "splits", self.splits or declared.splits)
            object.__setattr__(self, "primary_metric", declared.metric)
            object.__setattr__(self, "summary_split", self.summary_split or declared.summary_split)

    def vocabulary(self) -> Vocabulary | None:
        """The names generic layers show for this task's results; None when it declares no headline metric."""
        return Vocabulary.of(self)


#: the kinds of transport (`TransportSpec.kind`): what the session builds for each, and the one call form its factory
#: gets (docs/architecture.md, "How a run is assembled")
IN_PROCESS = "in-process"    # clients in this process: the session builds every ClientNode; factory(nodes, ctx, **knobs)
SPAWNS = "spawns"            # client programs it starts itself; no node is built here; factory(ctx, **knobs)
REMOTE = "remote"            # remote clients that connect: started by its own command, which hands over its `link`
                             # (a Flower Grid, a drop server's home); factory(ctx, link, **knobs)
TRANSPORT_KINDS = (IN_PROCESS, SPAWNS, REMOTE)


@dataclass(frozen=True)
class TransportSpec:
    name: str
    description: str
    factory: Callable[..., Any]                 # see `kind` for its call form; returns a Transport (modfl.core.transport)
    params: tuple[Param, ...] = ()
    config: type | None = None
    kind: str = IN_PROCESS
    #: a remote transport's own command (said when `modfl train --transport NAME` is tried instead)
    launcher: str = ""

    def __post_init__(self):
        if self.kind not in TRANSPORT_KINDS:
            raise TypeError(f"TransportSpec {self.name!r}: kind must be one of {', '.join(TRANSPORT_KINDS)}, "
                            f"not {self.kind!r}")
        _derive_params(self)


@dataclass(frozen=True)
class CommandSpec:
    """A `modfl NAME ...` command contributed by a plugin (the GPD commands `data`, `eval`, ... are such plugins):
    either a typer app with sub-commands (`modfl data synth`) or one function (`modfl eval CHECKPOINT`)."""
    name: str
    description: str
    typer_app: Any = None
    command: Callable[..., Any] | None = None

    def __post_init__(self):
        if (self.typer_app is None) == (self.command is None):
            raise TypeError(f"CommandSpec {self.name!r}: give exactly one of typer_app or command")


@dataclass(frozen=True)
class CodecSpec:
    """An update codec (docs/plugins.md, "Codecs"): `factory(arg, error_feedback)` returns a `modfl.core.codec.Codec`.
    `arg` is the text after the colon of a spec (`topk:0.01` -> "0.01", None when absent); `error_feedback` is True
    for `NAME+ef`, False for `NAME-ef`, None for the codec's own default. A bad argument raises CodecError."""
    name: str
    description: str
    factory: Callable[..., Any]
    #: what `arg` may be, for `modfl plugins` and the error of a bad spec ("" when the codec takes none)
    arg_help: str = ""


@dataclass(frozen=True)
class AggregatorSpec:
    """An aggregation rule (docs/plugins.md, "Aggregators"): `factory(arg)` returns a `modfl.core.aggregator.
    Aggregator`. `arg` is the text after the first colon of a spec (`trimmed:0.1` -> "0.1", None when absent); a bad
    argument raises `modfl.core.aggregator.AggregatorError`."""
    name: str
    description: str
    factory: Callable[..., Any]
    #: what `arg` may be, for `modfl plugins` and the error of a bad spec ("" when the rule takes none)
    arg_help: str = ""


@dataclass(frozen=True)
class ObserverSpec:
    """An observer of runs (docs/plugins.md, "Observers"): `factory(**options)` returns a `modfl.core.observer.
    Observer`; `options` are its declared `params`, which live in the run's `[log]` table (flags: `--<name>`, so give
    them a prefix: `mlflow_uri`). `requires`: importable modules it needs; when one is missing, `--log NAME` is refused
    in one line naming `install` (e.g. "pip install 'modfl[tracking]'") before any run directory is made."""
    name: str
    description: str
    factory: Callable[..., Any]
    params: tuple[Param, ...] = ()
    requires: tuple[str, ...] = ()
    install: str = ""


SPEC_TYPES = {"strategies": StrategySpec, "models": ModelSpec, "tasks": TaskSpec, "transports": TransportSpec,
              "codecs": CodecSpec, "aggregators": AggregatorSpec, "observers": ObserverSpec, "commands": CommandSpec}


@dataclass
class PluginInfo:
    group: str
    name: str
    value: str
    distribution: str
    version: str
    error: str | None = None
    detail: str = ""                # the traceback of a failed import (modfl plugins --verbose)
    description: str = ""
    entry_point: Any = field(default=None, repr=False)


def _autoload_disabled() -> bool:
    return os.environ.get("MODFL_DISABLE_PLUGIN_AUTOLOAD", "").strip() not in ("", "0", "false", "no")


def discover(kind: str, shadowed: list[PluginInfo] | None = None) -> dict[str, PluginInfo]:
    """Entry points of one group, by name, without importing anything. Built-ins win name clashes; the losers are
    appended to `shadowed` when a list is given (so `modfl plugins` can show them)."""
    group = GROUPS[kind]
    found: dict[str, PluginInfo] = {}
    for ep in metadata.entry_points(group=group):
        dist = ep.dist.name if ep.dist is not None else "?"
        version = ep.dist.version if ep.dist is not None else "?"
        if _autoload_disabled() and dist != BUILTIN_DIST:
            continue
        info = PluginInfo(kind, ep.name, ep.value, dist, version, entry_point=ep)
        prev = found.get(ep.name)
        if prev is not None and (prev.distribution, prev.value) == (dist, ep.value):
            continue                       # the same distribution seen twice on sys.path
        if prev is not None:
            loser = info if prev.distribution == BUILTIN_DIST else prev
            loser.error = (f"shadowed by the built-in {kind[:-1] if kind != 'strategies' else 'strategy'} "
                           f"of the same name" if BUILTIN_DIST in (dist, prev.distribution)
                           else f"name clash with {dist if loser is prev else prev.distribution}")
            if shadowed is not None:
                shadowed.append(loser)
            if loser is info:
                continue
        found[ep.name] = info
    return dict(sorted(found.items()))


def names(kind: str) -> list[str]:
    return list(discover(kind))


_cache: dict[tuple[str, str], Any] = {}


def load(kind: str, name: str):
    """The spec object of plugin `name` in group `kind`; PluginError (one line) if unknown or broken."""
    key = (kind, name)
    if key in _cache:
        return _cache[key]
    plugins = discover(kind)
    singular = kind[:-1] if kind != "strategies" else "strategy"
    if name not in plugins:
        known = ", ".join(plugins) or "(none installed)"
        raise PluginError(f"unknown {singular} {name!r}; known {kind}: {known}")
    info = plugins[name]
    try:
        obj = _isolated_load(info.entry_point)
    except BaseException as e:  # a broken third-party plugin must not take the CLI down (not even with sys.exit)
        if isinstance(e, KeyboardInterrupt):
            raise
        err = PluginError(f"{singular} plugin {name!r} ({info.distribution}) failed to load at {_where(e)}: "
                          f"{type(e).__name__}: {e}")
        err.detail = "".join(traceback.format_exception(type(e), e, e.__traceback__))
        raise err from None
    want = SPEC_TYPES[kind]
    if not isinstance(obj, want):
        raise PluginError(f"{singular} plugin {name!r} ({info.distribution}): entry point {info.value} resolves to "
                          f"{type(obj).__name__}, expected a modfl.core.plugins.{want.__name__}")
    if obj.name != name:
        raise PluginError(f"{singular} plugin {name!r} ({info.distribution}): its spec is named {obj.name!r}; "
                          f"the entry point name and spec name must agree")
    _cache[key] = obj
    return obj


def _isolated_load(entry_point):
    """Import a plugin with its prints sent to stderr, so `--json` output on stdout stays parseable."""
    with contextlib.redirect_stdout(sys.stderr):
        return entry_point.load()


def _where(e: BaseException) -> str:
    """file:line where a plugin's import failed: the innermost frame outside Python's import machinery."""
    if isinstance(e, SyntaxError) and e.filename:
        return f"{e.filename}:{e.lineno}"
    frames = [f for f in traceback.extract_tb(e.__traceback__)
              if "importlib" not in f.filename and not f.filename.startswith("<frozen")]
    if not frames:
        return "import"
    f = frames[-1]
    return f"{f.filename}:{f.lineno}"


def inspect_all() -> list[PluginInfo]:
    """Every plugin of every group, each loaded so its error (if any) can be reported."""
    rows = []
    for kind in GROUPS:
        shadowed: list[PluginInfo] = []
        for name, info in discover(kind, shadowed).items():
            if info.error is None:
                try:
                    spec = load(kind, name)
                    info.description = spec.description
                except PluginError as e:
                    info.error = (str(e).split(" failed to load ", 1)[-1] if " failed to load " in str(e)
                                  else str(e))
                    info.detail = getattr(e, "detail", "")
            rows.append(info)
        rows.extend(shadowed)
    return rows


def run_vocabulary(summary: dict | None, config: dict) -> Vocabulary | None:
    """A run's vocabulary: the one its summary.json recorded, else the one the `TaskSpec` of the task its config
    names declares (loading that spec imports the plugin's module); None when neither is known here."""
    recorded = Vocabulary.from_json((summary or {}).get("vocabulary"))
    name = (config.get("task") or {}).get("name")
    if recorded is not None or not isinstance(name, str) or not name:
        return recorded
    return _declared_vocabulary(name)


@functools.lru_cache(maxsize=None)
def _declared_vocabulary(name: str) -> Vocabulary | None:
    # cached: a suite's runs name one task, and one that is not installed is looked up once, not once per run
    try:
        return load("tasks", name).vocabulary()
    except PluginError:
        return None


def build_model(model_config: dict):
    """(spec, model) from a run config's [model] table (name, preset, knobs): the one way a run's model is rebuilt,
    by training, resume, `modfl eval` and inference alike. Knobs are validated against the spec's parameters."""
    from modfl.core.params import resolve_params
    from modfl.core.runparams import check_preset
    from modfl.errors import ConfigError
    name = model_config.get("name")
    if not name:
        raise ConfigError("the [model] table has no name; give the model plugin (see modfl models)")
    spec = load("models", str(name))
    preset = check_preset(spec, model_config.get("preset"))
    knobs = {k: v for k, v in model_config.items() if k not in ("name", "preset")}
    knobs = resolve_params(spec.params, knobs, f"model {name}")
    return spec, spec.factory(preset, **knobs)
