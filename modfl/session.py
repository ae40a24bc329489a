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
import inspect
import json
import shutil
from pathlib import Path
from typing import Any, Mapping

import torch

from modfl.core import plugins
from modfl.core.federation import Federation, Hooks
from modfl.core.params import Param, resolve_params
from modfl.core.rundir import config_hash, dump_toml, load_toml, new_run_dir, atomic_write_text
from modfl.core.transport import ClientRunner
from modfl.errors import ConfigError, UserError

DEFAULT_MODEL = "economicgrasp"
DEFAULT_STRATEGY = "adaptive"

RUN_PARAMS: tuple[Param, ...] = (
    Param("name", str, "", "run name (default: <method>-<model>)"),
    Param("seed", int, 0, "run seed (model init, client sampling order, local shuffles)", min=0),
    Param("rounds", int, 10, "communication rounds R", min=0),
    Param("clients", int, 20, "number of clients n", min=1),
    Param("local_epochs", int, 1, "local epochs per phase (tau; two-phase: tau1 = tau2 unless set)", min=1),
    Param("eval_every", int, 1, "evaluate every k rounds (0: only at the end)", min=0),
    Param("budget_gb", float, None, "stop before the communication budget (GB = 1e9 bytes) would be exceeded",
          min=0.0, nullable=True),
    Param("device", str, "cpu", "torch device (cpu, cuda, cuda:1)"),
    Param("out", str, "runs", "directory that holds run directories"),
    Param("lr", float, 1e-3, "Adam learning rate (the paper's fixed 0.001)", min=0.0),
    Param("transport", str, "memory", "client transport plugin (memory, or an installed one; see modfl plugins)"),
)
# the transport cannot change the trajectory (replies are accumulated in client-id order whatever their arrival
# order), so a run may be resumed on another one
RESUME_MUTABLE = {"rounds", "eval_every", "budget_gb", "device", "transport"}


def plugin_params(strategy: str, model: str) -> dict[str, tuple[Param, ...]]:
    mspec = plugins.load("models", model)
    sspec = plugins.load("strategies", strategy)
    tspec = plugins.load("tasks", mspec.task)
    return {"strategy": sspec.params, "model": mspec.params, "task": tspec.params}


def resolve_config(flags: Mapping[str, Any], extra: Mapping[str, Any], config_file: Path | None) -> dict:
    """Merge defaults, the config file and flags into a validated, fully resolved config."""
    base: dict[str, dict] = {"run": {}, "model": {}, "strategy": {}, "task": {}}
    if config_file is not None:
        data = load_toml(config_file)
        unknown = [k for k in data if k not in base]
        if unknown:
            raise ConfigError(f"{config_file}: unknown section(s) {', '.join(unknown)}; "
                              "allowed: [run], [model], [strategy], [task]")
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
    preset = flags.get("preset") or base["model"].get("preset") or mspec.default_preset
    if preset not in mspec.presets:
        raise ConfigError(f"unknown preset {preset!r} for model {model_name}; known presets: {', '.join(mspec.presets)}")

    run_given = {**tspec.run_defaults, **base["run"]}
    for k in [p.name for p in RUN_PARAMS]:
        if flags.get(k) is not None:
            run_given[k] = flags[k]
    run = resolve_params(RUN_PARAMS, run_given, f"{where_file} [run]")
    plugins.load("transports", run["transport"])          # unknown or broken: one line listing the known ones

    sections = {"strategy": sspec.params, "model": mspec.params, "task": tspec.params}
    given = {sec: {k: v for k, v in base[sec].items() if k not in ("name", "preset")} for sec in sections}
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
    }
    return resolved


def _knobs(section: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in section.items() if k not in ("name", "preset")}


class Assembled:
    """Everything a run needs, built from a resolved config."""

    def __init__(self, config: dict, run_dir: Path | None, hooks: Hooks | None = None):
        self.config = config
        run = config["run"]
        mspec = plugins.load("models", config["model"]["name"])
        sspec = plugins.load("strategies", config["strategy"]["name"])
        tspec = plugins.load("tasks", config["task"]["name"])
        tspec_t = plugins.load("transports", run.get("transport", "memory"))
        device = run["device"]
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise ConfigError(f"--device {device}: CUDA is not available on this machine; use --device cpu")
        try:
            torch.device(device)
        except RuntimeError:
            raise ConfigError(f"--device {device!r} is not a torch device (try cpu or cuda)") from None
        seed = run["seed"]
        torch.manual_seed(seed)
        self.model = mspec.factory(config["model"]["preset"], **_knobs(config["model"])).to(device)
        task_kwargs = _knobs(config["task"])
        hints = model_hints(mspec, self.model)
        if hints and _accepts(tspec.factory, "hints"):
            task_kwargs["hints"] = hints
        self.task = tspec.factory(num_clients=run["clients"], seed=seed, **task_kwargs)
        self.partition = self.model.partition()
        self.partition.validate(self.model.state_dict().keys())
        global_state = {k: v.detach().to("cpu").clone() for k, v in self.model.state_dict().items()}
        self.strategy = sspec.factory(**_knobs(config["strategy"]))
        runners = [ClientRunner(c, self.task.client_dataset(c), self.task.collate, self.task.batch_size, self.model,
                                self.partition, global_state, seed, lr=run["lr"], device=device)
                   for c in range(self.task.num_clients)]
        self.transport = tspec_t.factory(runners)
        self.federation = Federation(
            model=self.model, task=self.task, strategy=self.strategy, transport=self.transport,
            partition=self.partition, global_state=global_state, rounds=run["rounds"], seed=seed,
            local_epochs=run["local_epochs"], run_dir=run_dir, eval_every=run["eval_every"],
            budget_bytes=None if run["budget_gb"] is None else int(run["budget_gb"] * 1e9),
            hooks=hooks, config_hash=config_hash(_identity(config)))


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
    return {"run": run, "model": config["model"], "strategy": config["strategy"], "task": config["task"]}


def start_run(config: dict, hooks: Hooks | None = None) -> tuple[Assembled, Path]:
    run = config["run"]
    sspec_label = config["strategy"]["name"]
    name = run["name"] or f"{sspec_label}-{config['model']['name']}"
    date = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    run_dir = new_run_dir(Path(run["out"]), name, date)
    try:
        asm = Assembled(config, run_dir, hooks)
    except BaseException:
        # nothing was trained: do not leave an empty run directory behind
        shutil.rmtree(run_dir, ignore_errors=True)
        raise
    atomic_write_text(run_dir / "config.toml", dump_toml(config))
    desc = asm.task.describe()
    if desc:  # e.g. which scenes each client holds
        atomic_write_text(run_dir / "data.json", json.dumps(desc, indent=1))
    return asm, run_dir


def resume_run(run_dir: Path, flags: Mapping[str, Any], extra: Mapping[str, Any],
               hooks: Hooks | None = None) -> tuple[Assembled, Path]:
    run_dir = Path(run_dir)
    cfg_path = run_dir / "config.toml"
    if not cfg_path.exists():
        raise UserError(f"--resume {run_dir}: no config.toml there; is this a modfl run directory?")
    if not (run_dir / "checkpoints" / "latest.json").exists():
        raise UserError(f"--resume {run_dir}: the run has no checkpoint yet (it stopped before its first round "
                        "completed); start it again instead")
    stored = load_toml(cfg_path)
    for what in ("model", "strategy"):
        want = flags.get(what)
        have = stored.get(what, {}).get("name")
        if want and want != have:
            raise ConfigError(f"--resume {run_dir}: that run used {what} {have!r}, not {want!r}; "
                              f"drop --{what} or start a new run")
    if flags.get("preset") and flags["preset"] != stored["model"].get("preset"):
        raise ConfigError(f"--resume {run_dir}: that run used preset {stored['model'].get('preset')!r}; "
                          "the preset cannot change on resume")
    changed = {k: v for k, v in flags.items() if v is not None and k not in ("model", "strategy", "preset")
               and stored["run"].get(k) != v}
    bad = sorted(set(changed) - RESUME_MUTABLE)
    if bad or extra:
        names = [f"--{k.replace('_', '-')}" for k in bad] + [f"--{k.replace('_', '-')}" for k in extra]
        raise ConfigError(f"--resume {run_dir}: {', '.join(names)} cannot change when resuming "
                          f"(only {', '.join('--' + k.replace('_', '-') for k in sorted(RESUME_MUTABLE))} can)")
    config = resolve_config({}, {}, cfg_path)
    for k, v in changed.items():
        config["run"][k] = v
    asm = Assembled(config, run_dir, hooks)
    asm.federation.resume()
    if changed:
        atomic_write_text(cfg_path, dump_toml(config))
    return asm, run_dir
