"""Resolving a run's configuration and assembling a Federation from plugins.

Configuration layers, later wins: built-in defaults < `--config FILE.toml` < command-line flags. The resolved config is
written to the run directory as `config.toml`, which `modfl train --config` accepts unchanged, so every run can be
re-run. Layout:

    [run]       name, seed, rounds, clients, local_epochs, eval_every, budget_gb, device, out, lr
    [model]     name, preset, <the model's declared knobs>
    [strategy]  name, <the strategy's declared parameters>
    [task]      name, <the task's declared knobs>
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass
import inspect
import json
import shutil
from pathlib import Path
from typing import Any, Mapping

import torch

from modfl.core import plugins
from modfl.core.federation import Federation, Hooks
from modfl.core.checks import check_device, check_writable_dir
from modfl.core.params import Param, resolve_params
from modfl.core.runparams import (DEFAULT_MODEL, DEFAULT_STRATEGY, RESUME_MUTABLE, RUN_PARAMS,  # noqa: F401
                                  check_preset)
from modfl.core.plan import build_context, plan_phase
from modfl.core.rundir import MAX_NAME, RunDir, config_hash, load_toml, read_json
from modfl.core.threads import apply_threads, choose_threads
from modfl.core.transport import ClientNode
from modfl.errors import ConfigError, UserError



def plugin_params(strategy: str, model: str) -> dict[str, tuple[Param, ...]]:
    mspec = plugins.load("models", model)
    sspec = plugins.load("strategies", strategy)
    tspec = plugins.load("tasks", mspec.task)
    return {"strategy": sspec.params, "model": mspec.params, "task": tspec.params}


def resolve_config(flags: Mapping[str, Any], extra: Mapping[str, Any], config_file: Path | None,
                   data: Mapping[str, Any] | None = None) -> dict:
    """Merge defaults, the config file (or `data`, a dict in its layout) and flags into a validated, resolved config."""
    base: dict[str, dict] = {"run": {}, "model": {}, "strategy": {}, "task": {}, "transport": {}}
    if config_file is not None:
        data = load_toml(config_file)
    if data is not None:
        config_file = config_file or Path("config")
        unknown = [k for k in data if k not in base]
        if unknown:
            raise ConfigError(f"{config_file}: unknown section(s) {', '.join(unknown)}; "
                              "allowed: [run], [model], [strategy], [task], [transport]")
        for sec, vals in data.items():
            if not isinstance(vals, dict):
                raise ConfigError(f"{config_file}: {sec} must be a table ([{sec}])")
            base[sec].update(vals)
    where_file = str(config_file) if config_file else "config"
    # the names of the plugins decide which parameters exist
    model_name = flags.get("model") or base["model"].get("name") or DEFAULT_MODEL
    strat_name = flags.get("strategy") or base["strategy"].get("name") or DEFAULT_STRATEGY
    mspec = plugins.load("models", str(model_name))
    sspec = plugins.load("strategies", str(strat_name))
    tspec = plugins.load("tasks", mspec.task)
    task_name = base["task"].get("name", mspec.task)
    if task_name != mspec.task:
        raise ConfigError(f"{where_file}: model {model_name} serves task {mspec.task!r}, not {task_name!r}")
    preset = check_preset(mspec, flags.get("preset") or base["model"].get("preset"))

    run_given = {**tspec.run_defaults, **base["run"]}
    for k in [p.name for p in RUN_PARAMS]:
        if flags.get(k) is not None:
            run_given[k] = flags[k]
    run = resolve_params(RUN_PARAMS, run_given, f"{where_file} [run]")
    trspec = plugins.load("transports", run["transport"])  # unknown or broken: one line listing the known ones

    sections = {"strategy": sspec.params, "model": mspec.params, "task": tspec.params, "transport": trspec.params}
    given = {sec: {k: v for k, v in base[sec].items() if k not in ("name", "preset")} for sec in sections}
    if flags.get("transport") and flags["transport"] != base["run"].get("transport", flags["transport"]):
        # the file's [transport] options belong to the transport it named; another one starts from its own defaults
        given["transport"] = {}
    for name, value in extra.items():
        for sec, params in sections.items():
            if any(p.name == name for p in params):
                given[sec][name] = value
                break
        else:
            known = sorted({p.flag for ps in sections.values() for p in ps})
            raise ConfigError(f"unknown option --{name.replace('_', '-')} for strategy {strat_name} / model "
                              f"{model_name}; their options: {', '.join(known) or '(none)'}")
    resolved = {
        "run": run,
        "model": {"name": mspec.name, "preset": preset, **resolve_params(mspec.params, given["model"],
                                                                        f"model {mspec.name}")},
        "strategy": {"name": sspec.name, **resolve_params(sspec.params, given["strategy"],
                                                          f"strategy {sspec.name}")},
        "task": {"name": tspec.name, **resolve_params(tspec.params, given["task"], f"task {tspec.name}")},
        "transport": resolve_params(trspec.params, given["transport"], f"transport {trspec.name}"),
    }
    return resolved


def check_config(config: dict) -> None:
    """What can be checked of a resolved config without building anything: paths, device, name. Called before a run
    directory is made, so a refused start leaves nothing behind."""
    run = config["run"]
    check_writable_dir(run["out"], "--out")
    check_device(run["device"])
    name = run["name"] or f"{config['strategy']['name']}-{config['model']['name']}"
    if len(name) > MAX_NAME:
        raise ConfigError(f"--name is {len(name)} characters; at most {MAX_NAME} (it becomes a directory name)")
    tspec = plugins.load("tasks", config["task"]["name"])
    if tspec.precheck is not None:   # e.g. the GPD task's data root layout, before any data is generated or read
        tspec.precheck(**_knobs(config["task"]))


def precheck_strategy(sspec, config: dict, model) -> None:
    """Set up a copy of the strategy against the model's partition and plan its first phase, with placeholder sample
    counts: a bad --zeta or --modules is refused before the task builds (or generates) any data."""
    import copy
    run = config["run"]
    part = model.partition()
    state = {k: v.detach() for k, v in model.state_dict().items()}
    n = run["clients"]
    ctx = build_context(part, state, n, {c: 1 for c in range(n)}, run["rounds"], run["local_epochs"], run["seed"])
    probe = copy.deepcopy(sspec.factory(**_knobs(config["strategy"])))
    probe.setup(ctx)
    if run["rounds"] > 0:
        plan_phase(ctx, probe.begin_round(0), where=f"strategy {probe.label()}, round 0")


def _knobs(section: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in section.items() if k not in ("name", "preset")}


class Assembled:
    """Everything a run needs, built from a resolved config."""

    def __init__(self, config: dict, run_dir: Path | None, hooks: Hooks | None = None, remote=None,
                 threads: int = 0):
        """`remote`: (transport factory(template) -> Transport, {client: enrolled samples}) for clients that run
        elsewhere (a file drop): then no client is built here and no client data is read. `threads` > 0 overrides
        the config's thread choice (a resumed auto run reuses the count it started with)."""
        self.config = config
        run = config["run"]
        mspec = plugins.load("models", config["model"]["name"])
        sspec = plugins.load("strategies", config["strategy"]["name"])
        tspec = plugins.load("tasks", config["task"]["name"])
        tspec_t = plugins.load("transports", run.get("transport", "memory"))
        device = run["device"]
        check_device(device)
        self.threads = apply_threads(threads if threads else choose_threads(run.get("threads", 0)))
        seed = run["seed"]
        torch.manual_seed(seed)
        self.model = plugins.build_model(config["model"])[1].to(device)
        # the strategy's own checks (zeta <= modules, known --modules) before the task, which may generate data
        precheck_strategy(sspec, config, self.model)
        task_kwargs = _knobs(config["task"])
        hints = model_hints(mspec, self.model)
        if hints and _accepts(tspec.factory, "hints"):
            task_kwargs["hints"] = hints
        self.task = tspec.factory(num_clients=run["clients"], seed=seed, **task_kwargs)
        self.partition = self.model.partition()
        self.partition.validate(self.model.state_dict().keys())
        global_state = {k: v.detach().to("cpu").clone() for k, v in self.model.state_dict().items()}
        self.strategy = sspec.factory(**_knobs(config["strategy"]))
        client_samples = None
        if remote is not None:
            make_transport, client_samples = remote
            self.transport = make_transport(global_state)
        else:
            self.transport = self._local_transport(config, run_dir, tspec_t, global_state, seed, device)
        self.federation = Federation(
            model=self.model, task=self.task, strategy=self.strategy, transport=self.transport,
            partition=self.partition, global_state=global_state, rounds=run["rounds"], seed=seed,
            local_epochs=run["local_epochs"], run_dir=run_dir, eval_every=run["eval_every"],
            budget_bytes=None if run["budget_gb"] is None else int(run["budget_gb"] * 1e9),
            hooks=hooks, config_hash=config_hash(_identity(config)), client_samples=client_samples)

    def _local_transport(self, config, run_dir, tspec_t, global_state, seed, device):
        """In-process client nodes (the memory engine), or a transport that starts its own client processes."""
        run = config["run"]
        knobs = dict(config.get("transport", {}))
        runners = [ClientNode(c, self.task.client_dataset(c), self.task.collate, self.task.batch_size, self.model,
                                self.partition, global_state, seed, lr=run["lr"], device=device)
                   for c in range(self.task.num_clients)]
        if _accepts(tspec_t.factory, "context"):
            ctx = TransportContext(config=config, run_dir=Path(run_dir) if run_dir is not None else None,
                                   global_state=global_state,
                                   client_samples={c: len(r.samples) for c, r in enumerate(runners)})
            return tspec_t.factory(runners, context=ctx, **knobs)
        return tspec_t.factory(runners, **knobs)


@dataclass(frozen=True)
class TransportContext:
    """What a transport that runs its clients itself (a file drop with local client processes) needs to start them:
    the resolved config (the clients build their node from it), the run directory, the initial model's tensors
    (shapes and dtypes of updates) and the clients' sample counts (enrolment)."""
    config: dict
    run_dir: Path | None
    global_state: Mapping[str, torch.Tensor]
    client_samples: Mapping[int, int]


def model_hints(mspec, model) -> dict:
    """What a task learns from the built model: the plugin's task_hints plus its collate (ModelSpec.collate)."""
    hints = dict(mspec.task_hints(model)) if mspec.task_hints is not None else {}
    if mspec.collate is not None:
        hints["collate"] = mspec.collate
    return hints


def _accepts(fn, name: str) -> bool:
    """Whether `fn` takes keyword `name` (named, or through **kwargs)."""
    params = inspect.signature(fn).parameters.values()
    return any(p.name == name or p.kind is inspect.Parameter.VAR_KEYWORD for p in params)


def _identity(config: dict) -> dict:
    """The part of the config that defines the run's trajectory (resume checks it)."""
    run = {k: v for k, v in config["run"].items() if k not in RESUME_MUTABLE | {"out", "name"}}
    # the transport (and its [transport] options) cannot change the trajectory, so they are not part of it
    return {"run": run, "model": config["model"], "strategy": config["strategy"], "task": config["task"]}


def start_run(config: dict, hooks: Hooks | None = None, remote=None) -> tuple[Assembled, Path]:
    """Check, make the run directory, assemble and write config/data; a refused start leaves no directory.
    `remote(run_dir)` gives `Assembled`'s `remote` for clients that run elsewhere (Flower nodes), once the run
    directory exists (their transport logs into it)."""
    run = config["run"]
    check_config(config)
    sspec_label = config["strategy"]["name"]
    name = run["name"] or f"{sspec_label}-{config['model']['name']}"
    date = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    rd = RunDir.create(Path(run["out"]), name, date)
    try:
        asm = Assembled(config, rd, hooks, remote=remote(rd) if remote is not None else None)
        asm.federation.check_first_phase()
    except BaseException:
        # nothing was trained: do not leave an empty run directory behind
        shutil.rmtree(rd.path, ignore_errors=True)
        raise
    rd.write_config(config)
    desc = asm.task.describe()
    if desc:  # e.g. which scenes each client holds
        rd.write_json(rd.data, desc)
    return asm, rd.path


def resume_run(run_dir: Path, flags: Mapping[str, Any], extra: Mapping[str, Any],
               hooks: Hooks | None = None) -> tuple[Assembled, Path]:
    rd = RunDir(run_dir)
    run_dir, cfg_path = rd.path, rd.config
    if not cfg_path.exists():
        raise UserError(f"--resume {run_dir}: no config.toml there; is this a modfl run directory?")
    # no latest.json: killed during round 0; Federation.resume starts it over (the untrained evaluation is kept)
    info = read_json(rd.latest, "; the run cannot be resumed from it") if rd.latest.exists() else None
    stored = load_toml(cfg_path)
    if not all(isinstance(stored.get(sec), dict) for sec in ("run", "model", "strategy")):
        raise UserError(f"{cfg_path} is damaged: it lacks its [run], [model] or [strategy] table")
    for what in ("model", "strategy"):
        want = flags.get(what)
        have = stored.get(what, {}).get("name")
        if want and want != have:
            raise ConfigError(f"--resume {run_dir}: that run used {what} {have!r}, not {want!r}; "
                              f"drop --{what} or start a new run")
    if flags.get("preset") and flags["preset"] != stored["model"].get("preset"):
        raise ConfigError(f"--resume {run_dir}: that run used preset {stored['model'].get('preset')!r}; "
                          "the preset cannot change on resume")
    by_name = {p.name: p for p in RUN_PARAMS}
    changed = {k: by_name[k].coerce(v, f"--resume {run_dir}") if k in by_name else v for k, v in flags.items()
               if v is not None and k not in ("model", "strategy", "preset") and stored["run"].get(k) != v}
    bad = sorted(set(changed) - RESUME_MUTABLE)
    if bad or extra:
        names = [f"--{k.replace('_', '-')}" for k in bad] + [f"--{k.replace('_', '-')}" for k in extra]
        raise ConfigError(f"--resume {run_dir}: {', '.join(names)} cannot change when resuming "
                          f"(only {', '.join('--' + k.replace('_', '-') for k in sorted(RESUME_MUTABLE))} can)")
    done = int(info.get("next_round", 0)) if isinstance(info, dict) else 0
    if "rounds" in changed and changed["rounds"] < done:
        raise ConfigError(f"--resume {run_dir}: --rounds {changed['rounds']} is below the {done} rounds already "
                          f"completed; give --rounds {done} or more")
    config = resolve_config({}, {}, cfg_path)
    for k, v in changed.items():
        config["run"][k] = v
    check_device(config["run"]["device"])
    # an auto thread count is kept from the run's start: the count can change float reduction order, and a resumed
    # run ends bitwise like an uninterrupted one
    threads = int(info.get("threads", 0) or 0) if isinstance(info, dict) and not config["run"]["threads"] else 0
    asm = Assembled(config, rd, hooks, threads=threads)
    asm.federation.resume()
    if changed:  # only once the checkpoint has been restored and verified
        rd.write_config(config)
    return asm, run_dir


def finish_run(asm: Assembled, run_dir: Path) -> dict:
    """Everything a run writes once its rounds are done: final model and ledger, summary.json, plots; the summary."""
    from modfl.reporting.plots import write_plots
    fed = asm.federation
    fed.save_final()            # first: iso's final client models come from the transport
    asm.transport.close()       # e.g. Flower delivers the last broadcast and ends its simulation
    summary = fed.summary()
    summary.update({"model": asm.config["model"]["name"], "preset": asm.config["model"]["preset"],
                    "run_dir": str(run_dir)})
    rd = RunDir(run_dir)
    rd.write_json(rd.summary, summary)
    write_plots(run_dir, fed.metrics_lines, fed.ledger, asm.partition.names, asm.task.primary_metric)
    return summary


def train(config: Mapping[str, Any] | str | Path, *, resume: str | Path | None = None,
          hooks: Hooks | None = None, on_start=None) -> dict:
    """Run a federation from a config and return its summary; what `modfl train --config` does, minus the display.

    `config` is a dict in the config-file layout (`[run]`, `[model]`, `[strategy]`, `[task]`: missing keys take
    their defaults, unknown ones are refused) or the path of such a TOML file, e.g. a run's own `config.toml`.
    `resume` continues the run directory given instead (then `config` must be None). `on_start(asm, run_dir)` is
    called once the run directory exists, before training.
    """
    if resume is not None:
        if config is not None:
            raise ConfigError("resume takes the run's own config.toml; do not pass a config with it")
        asm, run_dir = resume_run(Path(resume), {}, {}, hooks=hooks)
    else:
        if isinstance(config, (str, Path)):
            cfg = resolve_config({}, {}, Path(config))
        else:
            cfg = resolve_config_dict(config)
        asm, run_dir = start_run(cfg, hooks=hooks)
    if on_start is not None:
        on_start(asm, run_dir)
    asm.federation.run()
    return finish_run(asm, run_dir)


def resolve_config_dict(data: Mapping[str, Any]) -> dict:
    """`resolve_config` for a config given as a dict in the config-file layout."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"config must be a dict in the config-file layout or a TOML path, not {type(data).__name__}")
    return resolve_config({}, {}, None, data=data)
