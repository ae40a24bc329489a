"""Suite files: shared settings x methods x seeds, planned into one `modfl train` config per (method, seed).

    # suites/example.toml
    seeds = [0, 1, 2]
    methods = ["t1", "a2", "m35", "normselect2"]   # labels (t<tau>, a<zeta>, m<digits>, iso, fedlama, any plugin)

    [run]       # shared [run] keys of a modfl config: clients, rounds, local_epochs, eval_every, budget_gb, lr ...
    clients = 4
    rounds = 24
    [model]     # name, preset and the model's knobs
    preset = "tiny"
    [task]      # the task's knobs (scenes_per_client, eval_frames, ...)
    scenes_per_client = 5

    [method.a2]                  # per-method overrides: any [run] key, plus model/task/codec/aggregate/privacy = {...}
    rounds = 12                  # a2 at R rounds of two phases against t1 at 2R rounds: equal local compute
    [method.normselect2]         # an explicit strategy for a label that is not one of the paper's
    strategy = "normselect"
    params = { zeta = 2 }

Each (method, seed) becomes `OUT/<method>/seed<k>/`, trained by `modfl train --config OUT/<method>/seed<k>.toml`.
The generated config holds only what the suite sets; `modfl train` resolves the rest from its defaults, exactly as for
a user, and its run directory's `config.toml` records the result.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from modfl.core.rundir import dump_toml
from modfl.errors import ConfigError

SECTIONS = ("run", "model", "task", "codec", "aggregate", "privacy", "attack", "log")
#: the tables a method may override besides [run] (and written into a run's config only when set)
_TABLES = ("model", "task", "codec", "aggregate", "privacy", "attack", "log")
# [run] keys that are the suite's business, not the user's: where runs go and what they are called
_RUNNER_OWNED = ("out", "name", "seed")
_LABEL = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


@dataclass(frozen=True)
class Method:
    label: str
    strategy: str
    params: dict[str, Any]
    overrides: dict[str, dict[str, Any]]     # section -> keys


@dataclass(frozen=True)
class PlannedRun:
    method: str
    seed: int
    run_dir: Path          # OUT/<method>/seed<k>
    config_path: Path      # OUT/<method>/seed<k>.toml
    config: dict           # the generated config (sections run, model, strategy, task)

    @property
    def staging(self) -> Path:
        """Where `modfl train` creates the run (it names directories <date>-<name>); moved to run_dir after."""
        return self.run_dir.parent / f".staging-{self.run_dir.name}"


@dataclass(frozen=True)
class Suite:
    name: str
    path: Path
    seeds: tuple[int, ...]
    methods: tuple[Method, ...]
    shared: dict[str, dict[str, Any]]

    def plan(self, out: Path, only: list[str] | None = None, sets: list[str] | None = None,
             seeds: list[int] | None = None) -> list[PlannedRun]:
        """One PlannedRun per (method, seed). `sets` ("section.key=value", TOML values) override every method's
        config last, after the per-method tables (e.g. a one-round smoke test of a long suite); `seeds` picks a
        subset of the suite's seeds."""
        forced = parse_sets(sets or [])
        if seeds:
            bad = [s for s in seeds if s not in self.seeds]
            if bad:
                raise ConfigError(f"--seeds {', '.join(map(str, bad))}: not a seed of suite {self.name} "
                                  f"(its seeds: {', '.join(map(str, self.seeds))}); add it to the suite's seeds")
        methods = self.methods
        if only:
            known = [m.label for m in methods]
            bad = [o for o in only if o not in known]
            if bad:
                raise ConfigError(f"--only {', '.join(bad)}: not a method of suite {self.name} "
                                  f"(its methods: {', '.join(known)})")
            methods = tuple(m for m in methods if m.label in only)
        runs = []
        for m in methods:
            for s in self.seeds:
                if seeds and s not in seeds:
                    continue
                cfg = run_config(self.shared, m, s)
                for (sec, key), v in forced.items():
                    cfg.setdefault(sec, {})[key] = v
                _tracking(cfg, self.name, m.label, Path(out))
                d = Path(out) / m.label / f"seed{s}"
                runs.append(PlannedRun(m.label, s, d, d.parent / f"seed{s}.toml", cfg))
        return runs


def method_strategy(label: str) -> tuple[str, dict[str, Any]]:
    """The paper's labels: t<tau> FedAvg, a<zeta> adaptive, m<digits> static module set; others name a plugin."""
    # one label grammar for `modfl cost` and suites
    from modfl.reporting.cost import method_strategy as _ms
    name, params = _ms(label)
    return name, dict(params)


def _table(v: Any, where: str) -> dict:
    if not isinstance(v, dict):
        raise ConfigError(f"{where} must be a table, e.g. {where.rsplit(' ', 1)[-1]} = {{ key = value }}")
    return dict(v)


def _parse_method(label: str, table: dict | None, where: str) -> Method:
    if not _LABEL.fullmatch(label):
        raise ConfigError(f"{where}: method label {label!r} must be letters, digits, '_', '-', '.' "
                          "(it names the method's folder)")
    table = dict(table or {})
    strategy = table.pop("strategy", None)
    params = _table(table.pop("params", {}), f"{where} [method.{label}] params")
    if strategy is None:
        strategy, implied = method_strategy(label)
        params = {**implied, **params}
    elif not isinstance(strategy, str):
        raise ConfigError(f"{where} [method.{label}] strategy must be a plugin name string")
    overrides: dict[str, dict[str, Any]] = {"run": {}, **{sec: {} for sec in _TABLES}}
    for sec in _TABLES:
        if sec in table:
            overrides[sec] = _table(table.pop(sec), f"{where} [method.{label}] {sec}")
    for k, v in table.items():
        if isinstance(v, dict):
            raise ConfigError(f"{where} [method.{label}]: unknown table {k!r}; allowed: params, "
                              f"{', '.join(_TABLES)}")
        if k in _RUNNER_OWNED:
            raise ConfigError(f"{where} [method.{label}] {k}: set by the suite runner; remove it")
        overrides["run"][k] = v
    return Method(label, strategy, params, overrides)


def load_suite(path: Path) -> Suite:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"suite file {path} does not exist") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"suite file {path} is not valid TOML: {e}") from None
    where = str(path)
    allowed = {"name", "seeds", "methods", "method", "description", *SECTIONS}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(allowed))}")
    seeds = data.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and s >= 0 for s in seeds):
        raise ConfigError(f"{where}: seeds must be a non-empty list of integers >= 0, e.g. seeds = [0, 1, 2]")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"{where}: seeds {seeds} repeat a seed")
    labels = data.get("methods")
    if not isinstance(labels, list) or not labels or not all(isinstance(x, str) for x in labels):
        raise ConfigError(f"{where}: methods must be a non-empty list of labels, e.g. methods = [\"t1\", \"a2\"]")
    if len(set(labels)) != len(labels):
        raise ConfigError(f"{where}: methods {labels} repeat a label")
    tables = _table(data.get("method", {}), f"{where} method")
    extra = sorted(set(tables) - set(labels))
    if extra:
        raise ConfigError(f"{where}: [method.{extra[0]}] configures a method that is not in methods = [...]; "
                          "add it to the list or remove the table")
    methods = tuple(_parse_method(lb, _table(tables.get(lb, {}), f"{where} [method.{lb}]"), where) for lb in labels)
    shared = {}
    for sec in SECTIONS:
        shared[sec] = _table(data.get(sec, {}), f"{where} {sec}")
    owned = [k for k in _RUNNER_OWNED if k in shared["run"]]
    if owned:
        raise ConfigError(f"{where} [run] {', '.join(owned)}: set by the suite runner (--out, seeds); remove it")
    if "name" in shared["task"] or any("name" in m.overrides["task"] for m in methods):
        raise ConfigError(f"{where}: [task] name follows from the model; remove it")
    name = data.get("name", path.stem)
    if not isinstance(name, str) or not _LABEL.fullmatch(name):
        raise ConfigError(f"{where}: name must be a short label (letters, digits, '_', '-', '.')")
    return Suite(name=name, path=path, seeds=tuple(seeds), methods=methods, shared=shared)


def parse_sets(sets: list[str]) -> dict[tuple[str, str], Any]:
    out: dict[tuple[str, str], Any] = {}
    for item in sets:
        lhs, eq, rhs = item.partition("=")
        sec, dot, key = lhs.strip().partition(".")
        if not eq or not dot or sec not in SECTIONS or not key:
            raise ConfigError(f"--set {item!r}: write SECTION.KEY=VALUE with SECTION one of {', '.join(SECTIONS)}, "
                              "e.g. --set run.rounds=1")
        if sec == "run" and key in _RUNNER_OWNED:
            raise ConfigError(f"--set {item!r}: run.{key} is set by the suite runner")
        try:
            value = tomllib.loads(f"v = {rhs.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = rhs.strip()          # a bare word: a string (e.g. --set task.synth_preset=ci)
        out[(sec, key)] = value
    return out


def run_config(shared: dict[str, dict[str, Any]], method: Method, seed: int) -> dict:
    """The `modfl train --config` file of one (method, seed): shared settings, then the method's overrides."""
    cfg: dict[str, dict[str, Any]] = {}
    for sec in SECTIONS:
        cfg[sec] = {**shared.get(sec, {}), **method.overrides.get(sec, {})}
    cfg["run"]["seed"] = seed
    cfg["run"]["name"] = f"seed{seed}"
    cfg["strategy"] = {"name": method.strategy, **method.params}
    keep = ("run", "model", "strategy", "task") + tuple(sec for sec in ("codec", "aggregate", "privacy", "attack", "log")
                                                        if cfg[sec])
    return {k: cfg[k] for k in keep}


def _tracking(cfg: dict, suite: str, method: str, out: Path) -> None:
    """A suite whose runs log (`[run] log`): every run says its suite and method, and MLflow runs share one store and
    one experiment, `<out>/mlflow.db` / the suite's name, unless the suite names others (docs/tracking.md)."""
    from modfl.core.runparams import RUN_PARAM
    names = RUN_PARAM["log"].coerce(cfg["run"].get("log") or [], f"suite {suite} [run] log")
    if not names:
        return
    log = cfg.setdefault("log", {})
    log.setdefault("suite", suite)
    log.setdefault("method", method)
    if "mlflow" in names:
        log.setdefault("mlflow_uri", f"sqlite:///{Path(out).resolve() / 'mlflow.db'}")


def config_text(run: PlannedRun, suite: Suite) -> str:
    head = (f"# generated by `modfl experiment {suite.path}` for method {run.method}, seed {run.seed};\n"
            f"# the suite file is the source: edit it, not this file\n")
    return head + dump_toml(run.config)
