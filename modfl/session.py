"""Resolving a run's configuration and assembling a Federation from plugins: the one start of every run
(docs/architecture.md, "How a run is assembled").

Configuration layers, later wins: built-in defaults < `--config FILE.toml` < command-line flags. The resolved config is
written to the run directory as `config.toml`, which `modfl train --config` accepts unchanged, so every run can be
re-run. Layout:

    [run]       the run parameters (modfl.core.runparams.RUN_PARAMS)
    [model]     name, preset, <the model's declared knobs>
    [strategy]  name, <the strategy's declared parameters>
    [task]      name, <the task's declared knobs>
    [transport] <the transport's declared options>
    [codec]     up, down, policy (docs/architecture.md, "Codecs")
    [aggregate] rule (docs/architecture.md, "Robust aggregation")
    [privacy]   mode, noise_multiplier, clip, delta, target_epsilon (docs/architecture.md, "Differential privacy")
    [log]       suite, method and the options of the observers [run] log names (docs/tracking.md)

Every entry point - `modfl train` on any transport, `modfl drop serve`, Flower's simulation and deployment ServerApp,
`modfl.train()` and every resume - goes through `launch`, so one bad config gets one message wherever it is given.
"""

from __future__ import annotations

import copy
import datetime as _dt
import itertools
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Any, Mapping, Sequence

import torch

from modfl.core import plugins
from modfl.core.checks import check_device, check_writable_dir, mem_available
from modfl.core.aggregator import parse_aggregator
from modfl.core.codecspec import parse_codecs
from modfl.core.federation import Federation
from modfl.core.observer import Observer, Observers, RunEnd
from modfl.core.locks import lock_dir, unlock_dir
from modfl.core.nodes import attack_of as run_attack, build_task, knobs, make_node, run_codecs
from modfl.core.params import NO_NEUTRAL, Param, check_file_types, resolve_params
from modfl.core.plan import build_context, plan_phase
from modfl.core.rundir import MAX_NAME, RunDir, config_hash, load_toml, read_json
from modfl.core.privacy import Privacy, PrivacySpec
from modfl.core.attack import parse_attack
from modfl.core.runparams import (AGGREGATE_FLAGS, AGGREGATE_PARAMS, ATTACK_FLAGS, ATTACK_PARAMS, CODEC_FLAGS, CODEC_PARAMS, LOG_PARAMS, PRIVACY_FLAGS,
                                  PRIVACY_PARAMS, TABLE_FLAGS, DEFAULT_MODEL, DEFAULT_STRATEGY, RESUME_MUTABLE, RUN_PARAM, RUN_PARAMS,
                                  check_preset)
from modfl.core.threads import apply_threads, choose_threads, usable_cpus
from modfl.core.transport import TransportContext
from modfl.errors import ConfigError, UserError

SECTIONS = ("run", "model", "strategy", "task", "transport", "codec", "aggregate", "privacy", "attack", "log")
# the observers every run has, before the ones [run] log names (the plot writer: a logger may upload its plots)
BUILTIN_OBSERVERS = ("plots",)
# keys of `flags` that name plugins rather than run parameters
PLUGIN_FLAGS = ("model", "strategy", "preset")


def plugin_params(strategy: str, model: str, transport: str | None = None) -> dict[str, tuple[Param, ...]]:
    """The options each plugin of a run declares (what `modfl train --help` lists beside the run parameters)."""
    mspec = plugins.load("models", model)
    sspec = plugins.load("strategies", strategy)
    tspec = plugins.load("tasks", mspec.task)
    trspec = plugins.load("transports", transport or RUN_PARAM["transport"].default)
    # every installed logger's options (each is a flag only when --log names its logger)
    logs = tuple(p for n in plugins.names("observers") if n not in BUILTIN_OBSERVERS
                 for p in plugins.load("observers", n).params)
    return {"strategy": sspec.params, "model": mspec.params, "task": tspec.params, "transport": trspec.params,
            "log": logs}


# -- configuration ---------------------------------------------------------------------------------------------------
def _file_layers(config_file: Path | None, data: Mapping[str, Any] | None) -> tuple[dict[str, dict], str]:
    """The config file's (or dict's) tables, checked for shape; and how to name it in messages."""
    base: dict[str, dict] = {sec: {} for sec in SECTIONS}
    if config_file is not None:
        data = load_toml(config_file)
    if data is not None:
        config_file = config_file or Path("config")
        unknown = [k for k in data if k not in base]
        if unknown:
            raise ConfigError(f"{config_file}: unknown section(s) {', '.join(unknown)}; "
                              "allowed: " + ", ".join(f"[{s}]" for s in SECTIONS))
        for sec, vals in data.items():
            if not isinstance(vals, dict):
                raise ConfigError(f"{config_file}: {sec} must be a table ([{sec}])")
            base[sec].update(vals)
    return base, str(config_file) if config_file else "config"


def _route_extra(extra: Mapping[str, Any], sections: Mapping[str, tuple[Param, ...]], given: dict[str, dict],
                 who: str) -> None:
    """Put each plugin option (`--zeta 3`) into the table of the plugin that declares it."""
    for name, value in extra.items():
        for sec, params in sections.items():
            if any(p.name == name for p in params):
                given[sec][name] = value
                break
        else:
            known = sorted({p.flag for ps in sections.values() for p in ps})
            raise ConfigError(f"unknown option --{name.replace('_', '-')} for {who}; their options: "
                              f"{', '.join(known) or '(none)'}")


def resolve_config(flags: Mapping[str, Any], extra: Mapping[str, Any], config_file: Path | None,
                   data: Mapping[str, Any] | None = None) -> dict:
    """Merge defaults, the config file (or `data`, a dict in its layout) and flags into a validated, resolved config.
    `flags`: run parameters by name plus model / strategy / preset; `extra`: the plugins' own options."""
    base, where_file = _file_layers(config_file, data)
    # the names of the plugins decide which parameters exist
    mspec = plugins.load("models", str(flags.get("model") or base["model"].get("name") or DEFAULT_MODEL))
    sspec = plugins.load("strategies", str(flags.get("strategy") or base["strategy"].get("name") or DEFAULT_STRATEGY))
    tspec = plugins.load("tasks", mspec.task)
    task_name = base["task"].get("name", mspec.task)
    if task_name != mspec.task:
        raise ConfigError(f"{where_file}: model {mspec.name} serves task {mspec.task!r}, not {task_name!r}")
    preset = check_preset(mspec, flags.get("preset") or base["model"].get("preset"))
    trspec_file = plugins.load("transports", str(base["run"].get("transport") or RUN_PARAM["transport"].default))
    for sec, params in (("run", RUN_PARAMS), ("model", mspec.params), ("strategy", sspec.params),
                        ("task", tspec.params), ("transport", trspec_file.params), ("codec", CODEC_PARAMS),
                        ("aggregate", AGGREGATE_PARAMS), ("privacy", PRIVACY_PARAMS), ("attack", ATTACK_PARAMS)):
        check_file_types(params, base[sec], f"{where_file} [{sec}]")
    run_given = {**tspec.run_defaults, **base["run"]}
    run_given.update({k: flags[k] for k in RUN_PARAM if flags.get(k) is not None})
    run = resolve_params(RUN_PARAMS, run_given, f"{where_file} [run]")
    trspec = plugins.load("transports", run["transport"])  # unknown or broken: one line listing the known ones
    sections = {"strategy": sspec.params, "model": mspec.params, "task": tspec.params, "transport": trspec.params,
                "log": log_params(run["log"], f"{where_file} [run] log")}
    given = {sec: knobs(base[sec]) for sec in sections}
    if flags.get("transport") and flags["transport"] != base["run"].get("transport", flags["transport"]):
        # the file's [transport] options belong to the transport it named; another one starts from its own defaults
        given["transport"] = {}
    _route_extra(extra, sections, given, f"strategy {sspec.name} / model {mspec.name}")
    config = {
        "run": run,
        "model": {"name": mspec.name, "preset": preset, **resolve_params(mspec.params, given["model"],
                                                                        f"model {mspec.name}")},
        "strategy": {"name": sspec.name, **resolve_params(sspec.params, given["strategy"],
                                                          f"strategy {sspec.name}")},
        "task": {"name": tspec.name, **resolve_params(tspec.params, given["task"], f"task {tspec.name}")},
        "transport": resolve_params(trspec.params, given["transport"], f"transport {trspec.name}"),
        "codec": resolve_codec(base["codec"], flags, where_file),
        "aggregate": resolve_aggregate(base["aggregate"], flags, where_file),
        "privacy": resolve_privacy(base["privacy"], flags, where_file),
        "attack": resolve_attack(base["attack"], flags, where_file),
        "log": resolve_params(sections["log"], given["log"], f"{where_file} [log]"),
    }
    run_privacy(config)         # DP and the rule agree
    return config


def log_params(names: list[str], where: str) -> tuple[Param, ...]:
    """The `[log]` table's parameters: modfl's own (suite, method) and those of each observer `[run] log` names,
    whose packages must be importable (a missing one is refused here, before any run directory is made)."""
    import importlib.util
    params = list(LOG_PARAMS)
    for name in names:
        if name in BUILTIN_OBSERVERS:
            raise ConfigError(f"{where}: {name} is always on; remove it from --log")
        spec = plugins.load("observers", name)
        missing = [m for m in spec.requires if importlib.util.find_spec(m) is None]
        if missing:
            raise ConfigError(f"--log {name} needs the {', '.join(missing)} package; install it: "
                              f"{spec.install or 'pip install ' + ' '.join(missing)}")
        params.extend(spec.params)
    return tuple(params)


def build_observers(config: Mapping[str, Any], extra: Sequence[Observer] = ()) -> Observers:
    """The run's observers: the built-in ones, then `extra` (an entry point's own: the CLI's display, the ones
    given to modfl.train), then one per name in `[run] log`, each built from its options in `[log]`."""
    log = config.get("log") or {}

    def made(name: str) -> Observer:
        spec = plugins.load("observers", name)
        return spec.factory(**{p.name: log.get(p.name, p.default) for p in spec.params})
    return Observers([*(made(n) for n in BUILTIN_OBSERVERS), *extra, *(made(n) for n in config["run"]["log"])])


def resolve_codec(given: Mapping[str, Any], flags: Mapping[str, Any], where: str) -> dict:
    """The `[codec]` table: the file's keys, then the flags (`--codec`, `--down-codec`, `--codec-policy`); every
    spec parsed now, so a bad one is refused before anything is built (module names: when the model is built)."""
    table = dict(given)
    table.update({key: flags[flag] for flag, key in CODEC_FLAGS.items() if flags.get(flag) is not None})
    codec = resolve_params(CODEC_PARAMS, table, f"{where} [codec]")
    parse_codecs(codec)
    return codec


def resolve_aggregate(given: Mapping[str, Any], flags: Mapping[str, Any], where: str) -> dict:
    """The `[aggregate]` table: the file's `rule`, then `--aggregate`; parsed now, so a bad spec is refused before
    anything is built."""
    table = dict(given)
    table.update({key: flags[flag] for flag, key in AGGREGATE_FLAGS.items() if flags.get(flag) is not None})
    aggregate = resolve_params(AGGREGATE_PARAMS, table, f"{where} [aggregate]")
    parse_aggregator(aggregate["rule"])
    return aggregate


def resolve_privacy(given: Mapping[str, Any], flags: Mapping[str, Any], where: str) -> dict:
    """The `[privacy]` table: the file's keys, then the DP flags; checked now (and the accountant's library found)."""
    table = dict(given)
    table.update({key: flags[flag] for flag, key in PRIVACY_FLAGS.items() if flags.get(flag) is not None})
    privacy = resolve_params(PRIVACY_PARAMS, table, f"{where} [privacy]")
    if PrivacySpec.from_table(privacy).active:
        from modfl.privacy.accountant import check_available
        check_available()
    return privacy


def resolve_attack(given: Mapping[str, Any], flags: Mapping[str, Any], where: str) -> dict:
    """The `[attack]` table (simulated hostile clients, core/attack.py): the file's keys, then --attack/--attackers;
    parsed now, so a bad spec is refused before anything is built."""
    table = dict(given)
    table.update({key: flags[flag] for flag, key in ATTACK_FLAGS.items() if flags.get(flag) is not None})
    attack = resolve_params(ATTACK_PARAMS, table, f"{where} [attack]")
    if not parse_attack(attack["kind"], attack["attackers"]).active and attack["attackers"] != 1:
        raise ConfigError(f"--attackers {attack['attackers']} needs --attack KIND (e.g. --attack signflip:4); "
                          "without it no client attacks")
    return attack


def run_privacy(config: Mapping[str, Any]) -> Privacy | None:
    """The run's DP mechanism with its accountant (None without --dp); central DP is its own rule (the noised
    sum), so it takes no --aggregate."""
    spec = PrivacySpec.from_table(config.get("privacy"))
    if not spec.active:
        return None
    if spec.mode == "central" and (config.get("aggregate") or {}).get("rule") not in (None, "", "mean"):
        raise ConfigError("--dp central aggregates by the noised sum of clipped updates itself; drop --aggregate, "
                          "or use --dp local (the server's rule then works on the noised uploads)")
    from modfl.privacy.accountant import epsilon
    return Privacy(spec, epsilon)


def run_aggregator(config: Mapping[str, Any]):
    """The run's aggregation rule (the mean for a config without an [aggregate] table)."""
    return parse_aggregator((config.get("aggregate") or {}).get("rule"))


def resolve_config_dict(data: Mapping[str, Any]) -> dict:
    """`resolve_config` for a config given as a dict in the config-file layout."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"config must be a dict in the config-file layout or a TOML path, not {type(data).__name__}")
    return resolve_config({}, {}, None, data=data)


def with_transport(config: dict, name: str, **options: Any) -> dict:
    """A copy of a resolved config on another transport (its [transport] options resolved against that one's)."""
    spec = plugins.load("transports", name)
    out = copy.deepcopy(config)
    out["run"]["transport"] = spec.name
    out["transport"] = resolve_params(spec.params, options, f"transport {spec.name}")
    return out


# -- checks made before anything is built -----------------------------------------------------------------------------
def run_name(config: Mapping[str, Any]) -> str:
    return config["run"]["name"] or f"{config['strategy']['name']}-{config['model']['name']}"


def check_config(config: dict, at: Path | None = None) -> None:
    """What can be checked of a resolved config without building anything: paths, device, name, the task's own
    precheck. Called before a run directory is made, so a refused start leaves nothing behind. `at`: the run
    directory itself when it is fixed (a resume, a drop server's HOME/run) instead of a new one under `--out`."""
    run = config["run"]
    if not str(run["out"]).strip():
        raise ConfigError("--out is empty; give the directory that holds run directories (default runs)")
    cpus = usable_cpus()
    if run["threads"] > cpus:
        raise ConfigError(f"--threads {run['threads']} exceeds the {cpus} CPU(s) this process may use, which would "
                          f"run many times slower; give at most {cpus} (0: auto)")
    if at is None:
        check_writable_dir(run["out"], "--out")
    else:
        check_writable_dir(at, "run directory")
    check_device(run["device"])
    name = run_name(config)
    if len(name) > MAX_NAME:
        raise ConfigError(f"--name is {len(name)} characters; at most {MAX_NAME} (it becomes a directory name)")
    _check_attack(config)
    tspec = plugins.load("tasks", config["task"]["name"])
    if tspec.precheck is not None:   # e.g. the GPD task's data root layout, before any data is generated or read
        tspec.precheck(**knobs(config["task"]))


def _check_attack(config: Mapping[str, Any]) -> None:
    """Simulated attackers are an experiment of the in-memory engine: its clients are this process's; a deployment's
    robots never take orders to attack from the server's config."""
    attack = run_attack(config)
    if not attack.active:
        return
    if config["run"]["transport"] != "memory":
        raise ConfigError(f"--attack simulates hostile clients in the in-memory engine only, not over --transport "
                          f"{config['run']['transport']}; for a real attack over the file drop see "
                          "tests/test_attack_filedrop.py")
    if attack.attackers >= config["run"]["clients"]:
        raise ConfigError(f"--attackers {attack.attackers} leaves no honest client among the "
                          f"{config['run']['clients']}; give at most {config['run']['clients'] - 1}")


def precheck_strategy(sspec, config: dict, model) -> None:
    """Set up a copy of the strategy against the model's partition and plan its first phase, with placeholder sample
    counts: a bad --zeta or --modules is refused before the task builds (or generates) any data."""
    run = config["run"]
    part = model.partition()
    state = {k: v.detach() for k, v in model.state_dict().items()}
    n = run["clients"]
    ctx = build_context(part, state, n, {c: 1 for c in range(n)}, run["rounds"], run["local_epochs"], run["seed"])
    probe = copy.deepcopy(sspec.factory(**knobs(config["strategy"])))
    probe.setup(ctx)
    if run["rounds"] > 0:
        plan_phase(ctx, probe.begin_round(0), where=f"strategy {probe.label()}, round 0")


def validate(config: dict, at: Path | None = None) -> None:
    """Every check `launch` makes before it builds the task: `modfl drop init` runs it before writing a federation, so
    a config it accepts is one the server will start."""
    check_config(config, at)
    check_transport(config, remote_ok=True)
    torch.manual_seed(config["run"]["seed"])
    model = plugins.build_model(config["model"])[1]
    precheck_strategy(plugins.load("strategies", config["strategy"]["name"]), config, model)
    run_codecs(config, model.partition())


def check_transport(config: Mapping[str, Any], link: Any = None, remote_ok: bool = False) -> None:
    """A remote transport is started by its own command (which holds the link to its clients); others take none."""
    spec = plugins.load("transports", config["run"]["transport"])
    if spec.kind == plugins.REMOTE and link is None and not remote_ok:
        raise ConfigError(f"transport {spec.name} serves remote clients; start it with "
                          f"{spec.launcher or 'its own command'}, not modfl train")
    if spec.kind != plugins.REMOTE and link is not None:
        raise ValueError(f"transport {spec.name} ({spec.kind}) takes no link to remote clients")


# -- assembly ---------------------------------------------------------------------------------------------------------
class Assembled:
    """Everything a run needs, built from a resolved config; the transport's kind decides what is built here
    (`TransportSpec.kind`): client nodes only for an in-process one, none for one that spawns its client programs or
    whose remote clients connect (then no client data is read here at all)."""

    def __init__(self, config: dict, run_dir: Path | None, observers: Sequence[Observer] = (), link: Any = None,
                 threads: int = 0):
        """`link`: a remote transport's connection to its clients (a Flower Grid, a drop server's home).
        `threads` > 0 overrides the config's thread choice (a resumed auto run reuses the count it started with)."""
        self.config = config
        run = config["run"]
        check_device(run["device"])
        check_transport(config, link)
        mspec = plugins.load("models", config["model"]["name"])
        sspec = plugins.load("strategies", config["strategy"]["name"])
        self.threads = apply_threads(threads or choose_threads(run.get("threads", 0)))
        torch.manual_seed(run["seed"])
        self.model = plugins.build_model(config["model"])[1].to(run["device"])
        # the strategy's own checks (zeta <= modules, known --modules) before the task, which may generate data
        precheck_strategy(sspec, config, self.model)
        self.codecs = run_codecs(config, self.model.partition())    # module names, before any data is made
        self.task = build_task(config, mspec, self.model, run["clients"])
        self.partition = self.model.partition()
        self.partition.validate(self.model.state_dict().keys())
        global_state = {k: v.detach().to("cpu").clone() for k, v in self.model.state_dict().items()}
        self.strategy = sspec.factory(**knobs(config["strategy"]))
        ctx = TransportContext(config=config, run_dir=Path(run_dir) if run_dir is not None else None,
                               global_state=global_state, threads=self.threads)
        self.transport, samples = self._transport(ctx, link)
        self.federation = Federation(
            model=self.model, task=self.task, strategy=self.strategy, transport=self.transport,
            partition=self.partition, global_state=global_state, rounds=run["rounds"], seed=run["seed"],
            local_epochs=run["local_epochs"], run_dir=run_dir, eval_every=run["eval_every"],
            budget_bytes=None if run["budget_gb"] is None else int(run["budget_gb"] * 1e9),
            observers=build_observers(config, observers), config=config, config_hash=config_hash(identity(config)),
            older_hashes=identity_hashes(config)[1:], client_samples=samples, threads=self.threads,
            codecs=self.codecs, aggregator=run_aggregator(config), privacy=run_privacy(config))

    def _transport(self, ctx: TransportContext, link: Any):
        """(transport, {client: samples}) in the one call form of the transport's kind."""
        spec = plugins.load("transports", self.config["run"]["transport"])
        opts = dict(self.config.get("transport", {}))
        if spec.kind == plugins.REMOTE:
            tr = spec.factory(ctx, link, **opts)
            samples = tr.enrolled()
            if samples is None:
                raise TypeError(f"remote transport {spec.name} reports no enrolled clients (Transport.enrolled)")
            return tr, dict(samples)
        if spec.kind == plugins.SPAWNS:
            samples = {c: len(self.task.client_dataset(c)) for c in range(self.task.num_clients)}
            return spec.factory(replace(ctx, client_samples=samples), **opts), samples
        codecs = self.codecs
        feedback = any(c.error_feedback for m in codecs.uplinks() for c in (m.default, *m.modules.values()))
        check_memory(self.task.num_clients, ctx.global_state, copies=1 + codecs.active + feedback)
        nodes = [make_node(self.config, self.task, c, self.model, self.partition, ctx.global_state,
                           self.config["run"]["device"]) for c in range(self.task.num_clients)]
        samples = {n.client_id: n.num_samples for n in nodes}
        return spec.factory(nodes, replace(ctx, client_samples=samples), **opts), samples


def check_memory(clients: int, state: Mapping[str, torch.Tensor], available: int | None = None,
                 copies: int = 1) -> None:
    """In-process clients each hold a copy of the model state (`copies` of it with codecs: the mirror of the
    server's model, error-feedback residuals): refuse a federation whose states alone would take more than 80 % of
    the memory available now, before building any (the kernel's OOM killer gives no message)."""
    need = clients * copies * sum(t.numel() * t.element_size() for t in state.values())
    available = mem_available() if available is None else available
    if available is not None and need > 0.8 * available:
        raise ConfigError(f"{clients} in-process clients need {need / 1e9:.1f} GB for their model states, more than "
                          f"80 % of the {available / 1e9:.1f} GB available; use fewer --clients, or a transport whose "
                          "clients run elsewhere (--transport filedrop or flower)")


def identity(config: Mapping[str, Any]) -> dict:
    """The part of the config that defines the run's trajectory (resume checks it): everything but the keys a resume
    may change, the transport (and its [transport] options) and where the run lives."""
    run = {k: v for k, v in config["run"].items() if k not in RESUME_MUTABLE | {"out", "name"}}
    out = {"run": run, "model": config["model"], "strategy": config["strategy"], "task": config["task"]}
    codec = config.get("codec") or {}
    if any(codec.get(k) not in (None, "", "none") for k in ("up", "down", "policy")):
        out["codec"] = codec        # only then: a run without codecs keeps the identity (and hash) it always had
    aggregate = config.get("aggregate") or {}
    if aggregate.get("rule") not in (None, "", "mean"):
        out["aggregate"] = aggregate    # likewise: a run with the mean keeps its identity
    privacy = config.get("privacy") or {}
    if privacy.get("mode") not in (None, "", "none"):
        out["privacy"] = privacy        # and a run without DP
    if run_attack(config).active:
        out["attack"] = config["attack"]    # and one without simulated attackers
    return out


def identity_hashes(config: Mapping[str, Any]) -> tuple[str, ...]:
    """The run's identity hash, then those a run of this config carries when an older modfl started it: the identity
    without some of the parameters that sit at their `neutral` value — any subset, since each modfl version added
    its own (docs/architecture.md, "Determinism and resume"). So a run started by an older modfl resumes after an
    upgrade, and an edit of any parameter is still refused: an edited parameter is off its neutral value on one side."""
    full = identity(config)
    declared = {"run": RUN_PARAMS, **plugin_params(config["strategy"]["name"], config["model"]["name"])}
    neutral = [(sec, k) for sec in ("run", "model", "strategy", "task") for k, v in full.get(sec, {}).items()
               if _at_neutral(declared.get(sec, ()), k, v)]
    if len(neutral) > MAX_NEUTRAL:     # 2^k hashes: beyond this many, only all-or-nothing and one at a time
        subsets = [[x] for x in neutral] + [neutral]
    else:
        subsets = [list(c) for n in range(1, len(neutral) + 1) for c in itertools.combinations(neutral, n)]
    hashes = [config_hash(full)]
    for subset in subsets:
        older = {sec: dict(table) for sec, table in full.items()}
        for sec, k in subset:
            del older[sec][k]
        hashes.append(config_hash(older))
    return tuple(hashes)


MAX_NEUTRAL = 10


def _at_neutral(params: Sequence[Param], key: str, value: Any) -> bool:
    return any(p.name == key and p.neutral is not NO_NEUTRAL and p.neutral == value for p in params)


# -- the one start ----------------------------------------------------------------------------------------------------
def _run_dir(config: dict, at: Path | None) -> tuple[RunDir, bool, bool]:
    """(run directory, fresh: no run there yet, made: created here). `at` None: a new dated one under --out."""
    if at is None:
        date = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        return RunDir.create(Path(config["run"]["out"]), run_name(config), date), True, True
    rd = RunDir(Path(at))
    if rd.config.exists():
        stored = resolve_config({}, {}, rd.config)
        if config_hash(identity(stored)) != config_hash(identity(config)):
            raise UserError(f"{rd.config} is another run's configuration than the one given; restore it, or use "
                            "a new run directory")
        return rd, False, False
    made = not rd.path.exists()
    rd.checkpoints.mkdir(parents=True, exist_ok=True)
    return rd, True, made


def _recorded_threads(rd: RunDir, config: dict) -> int:
    """A resumed auto-thread run reuses the count it started with (it can change float reduction order)."""
    if config["run"]["threads"] or not rd.latest.exists():
        return 0
    info = read_json(rd.latest, "; the run cannot be resumed from it")
    return int(info.get("threads", 0) or 0) if isinstance(info, dict) else 0


def launch(config: dict, *, at: Path | None = None, observers: Sequence[Observer] = (), link: Any = None
           ) -> tuple[Assembled, Path]:
    """Check, make or reopen the run directory, assemble, and either check the first phase (a fresh run) or restore
    the last checkpoint (a run directory that already holds this run). A refused fresh start leaves no directory.

    `at`: a fixed run directory (a resume, a drop server's HOME/run); None makes a new one under [run] out.
    `link`: a remote transport's connection to its clients (given by the command that serves them)."""
    check_config(config, at)
    check_transport(config, link)
    rd, fresh, made = _run_dir(config, at)
    try:
        lock_dir(rd.path, "run directory")     # one writer at a time (a second resume is refused, naming the first)
        asm = Assembled(config, rd.path, observers, link=link, threads=0 if fresh else _recorded_threads(rd, config))
        if fresh:
            asm.federation.check_first_phase()
        else:
            asm.federation.resume()
    except BaseException:
        if made:     # nothing was trained: do not leave an empty run directory behind
            unlock_dir(rd.path)
            shutil.rmtree(rd.path, ignore_errors=True)
        raise
    if fresh or load_toml(rd.config) != _as_written(config):
        rd.write_config(config)     # a resume's changed keys: only once the checkpoint is restored and verified
    desc = asm.task.describe() if fresh else None
    if desc:  # e.g. which scenes each client holds
        rd.write_json(rd.data, desc)
    return asm, rd.path


def _as_written(config: dict) -> dict:
    """The config as config.toml holds it after a round trip (None values are left out)."""
    return {sec: {k: v for k, v in vals.items() if v is not None} for sec, vals in config.items()}


def start_run(config: dict, observers: Sequence[Observer] = (), link: Any = None) -> tuple[Assembled, Path]:
    """A new run directory under [run] out (`launch` with no fixed directory)."""
    return launch(config, observers=observers, link=link)


def resume_config(run_dir: Path, flags: Mapping[str, Any], extra: Mapping[str, Any]) -> dict:
    """The one resume rule: the run's own config.toml, with only the [run] keys in RESUME_MUTABLE changed by `flags`
    and --rounds not below the rounds already completed; any other change is refused in one line."""
    rd = RunDir(run_dir)
    if not rd.config.exists():
        raise UserError(f"--resume {rd.path}: no config.toml there; is this a modfl run directory?")
    stored = load_toml(rd.config)
    if not all(isinstance(stored.get(sec), dict) for sec in ("run", "model", "strategy")):
        raise UserError(f"{rd.config} is damaged: it lacks its [run], [model] or [strategy] table")
    for what in ("model", "strategy"):
        if flags.get(what) and flags[what] != stored[what].get("name"):
            raise ConfigError(f"--resume {rd.path}: that run used {what} {stored[what].get('name')!r}, not "
                              f"{flags[what]!r}; drop --{what} or start a new run")
    if flags.get("preset") and flags["preset"] != stored["model"].get("preset"):
        raise ConfigError(f"--resume {rd.path}: that run used preset {stored['model'].get('preset')!r}; "
                          "the preset cannot change on resume")
    changed = {k: RUN_PARAM[k].coerce(v, f"--resume {rd.path}") if k in RUN_PARAM else v for k, v in flags.items()
               if v is not None and k not in PLUGIN_FLAGS and _stored_value(stored, k) != v}
    bad = sorted(set(changed) - RESUME_MUTABLE)
    # the loggers' options ([log]) never change what a run computes: a resume may give them (--mlflow-uri)
    log_names = changed.get("log", RUN_PARAM["log"].coerce(stored["run"].get("log", ()), str(rd.config)))
    log_ps = log_params(log_names, f"--resume {rd.path}: --log")
    log_extra = {k: v for k, v in extra.items() if any(p.name == k for p in log_ps)}
    extra = {k: v for k, v in extra.items() if k not in log_extra}
    if bad or extra:
        names = [f"--{k.replace('_', '-')}" for k in [*bad, *extra]]
        raise ConfigError(f"--resume {rd.path}: {', '.join(names)} cannot change when resuming "
                          f"(only {', '.join(RUN_PARAM[k].flag for k in sorted(RESUME_MUTABLE))} can)")
    info = read_json(rd.latest, "; the run cannot be resumed from it") if rd.latest.exists() else None
    done = int(info.get("next_round", 0)) if isinstance(info, dict) else 0
    if "rounds" in changed and changed["rounds"] < done:
        raise ConfigError(f"--resume {rd.path}: --rounds {changed['rounds']} is below the {done} rounds already "
                          f"completed; give --rounds {done} or more")
    config = resolve_config({}, {}, rd.config)
    config["run"].update(changed)
    if "log" in changed or log_extra:
        kept = {p.name: config["log"][p.name] for p in log_ps if p.name in config["log"]}
        config["log"] = resolve_params(log_ps, {**kept, **log_extra}, f"--resume {rd.path} [log]")
    if "transport" in changed and changed["transport"] != stored["run"].get("transport"):
        config = with_transport(config, changed["transport"])
    return config


def _stored_value(stored: Mapping[str, Any], flag: str) -> Any:
    """What a stored config.toml says for a flag: a [run] key, or a key of the table the flag sets (its default
    when the table or key is absent)."""
    if flag not in TABLE_FLAGS:
        return stored["run"].get(flag)
    table, key, default = TABLE_FLAGS[flag]
    section = stored.get(table) if isinstance(stored.get(table), dict) else {}
    return section.get(key, default)


def resume_run(run_dir: Path, flags: Mapping[str, Any], extra: Mapping[str, Any],
               observers: Sequence[Observer] = ()) -> tuple[Assembled, Path]:
    """Continue the run in `run_dir` from its last checkpoint (no latest.json: killed during round 0, started over)."""
    return launch(resume_config(run_dir, flags, extra), at=RunDir(run_dir).path, observers=observers)


def finish_run(asm: Assembled, run_dir: Path) -> dict:
    """Everything a run writes once its rounds are done: final model and ledger, summary.json; then the observers'
    run end (the plots, the loggers' artifacts) and close. Returns the summary."""
    fed = asm.federation
    fed.save_final()            # first: iso's final client models come from the transport
    asm.transport.close()       # e.g. Flower delivers the last broadcast and ends its simulation
    summary = fed.summary()
    summary.update({"model": asm.config["model"]["name"], "preset": asm.config["model"]["preset"],
                    "run_dir": str(run_dir)})
    rd = RunDir(run_dir)
    rd.write_json(rd.summary, summary)
    try:
        fed.observers.emit("run_end", RunEnd(summary=summary, run_dir=Path(run_dir), lines=tuple(fed.metrics_lines),
                                             ledger=fed.ledger, modules=tuple(asm.partition.names),
                                             primary_metric=asm.task.primary_metric))
    finally:
        fed.observers.close()
        unlock_dir(run_dir)
    return summary


def train(config: Mapping[str, Any] | str | Path, *, resume: str | Path | None = None,
          observers: Sequence[Observer] = (), on_start=None) -> dict:
    """Run a federation from a config and return its summary; what `modfl train --config` does, minus the display.

    `config` is a dict in the config-file layout (`[run]`, `[model]`, `[strategy]`, `[task]`: missing keys take
    their defaults, unknown ones are refused) or the path of such a TOML file, e.g. a run's own `config.toml`.
    `resume` continues the run directory given instead (then `config` must be None). `on_start(asm, run_dir)` is
    called once the run directory exists, before training.
    """
    if resume is not None:
        if config is not None:
            raise ConfigError("resume takes the run's own config.toml; do not pass a config with it")
        asm, run_dir = resume_run(Path(resume), {}, {}, observers=observers)
    else:
        cfg = resolve_config({}, {}, Path(config)) if isinstance(config, (str, Path)) else resolve_config_dict(config)
        asm, run_dir = start_run(cfg, observers=observers)
    if on_start is not None:
        on_start(asm, run_dir)
    asm.federation.run()
    return finish_run(asm, run_dir)
