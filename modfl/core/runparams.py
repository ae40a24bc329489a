"""The run's own parameters (`[run]` in a config), declared once: `modfl train`'s and `modfl drop init`'s flags,
the config-file keys, their validation and the resume rule all come from `RUN_PARAMS` (docs/architecture.md,
"How a run is assembled").

Also the run's defaults (model, strategy) and the one preset check, so no layer above keeps a copy.
"""

from __future__ import annotations

from modfl.core.params import Param
from modfl.errors import ConfigError

DEFAULT_MODEL = "economicgrasp"
DEFAULT_STRATEGY = "adaptive"
DEFAULT_TRANSPORT = "memory"

# Limits that turn an absurd count into a one-line refusal instead of a hang or the kernel's OOM killer: every client
# holds a model state in memory and a ledger row per module and phase, so memory is O(clients); 10,000 is far beyond
# the paper's 20 and any in-process federation this machine class can hold.
MAX_CLIENTS = 10_000
MAX_ROUNDS = 1_000_000
MAX_BUDGET_GB = 1e9          # an exabyte: anything above is "no budget", and 1e300 GB would overflow the byte count

RUN_PARAMS: tuple[Param, ...] = (
    Param("name", str, "", "run name (default: <method>-<model>)"),
    Param("seed", int, 0, "run seed (model init, client sampling order, local shuffles)", min=0),
    Param("rounds", int, 10, "communication rounds R", min=0, max=MAX_ROUNDS),
    Param("clients", int, 20, "number of clients n", min=1, max=MAX_CLIENTS),
    Param("local_epochs", int, 1, "local epochs per phase (tau; two-phase: tau1 = tau2 unless set)", min=1),
    Param("eval_every", int, 1, "evaluate every k rounds (0: only at the end)", min=0),
    Param("budget_gb", float, None, "stop before the communication budget (GB = 1e9 bytes) would be exceeded",
          min=0.0, max=MAX_BUDGET_GB, nullable=True),
    Param("device", str, "cpu", "torch device (cpu, cuda, cuda:1)"),
    Param("out", str, "runs", "directory that holds run directories"),
    Param("lr", float, 1e-3, "Adam learning rate (the paper's fixed 0.001)", min=0.0),
    Param("transport", str, DEFAULT_TRANSPORT, "client transport plugin (memory, or an installed one; see modfl "
          "plugins)"),
    Param("threads", int, 0, "CPU threads for training and evaluation (0: auto, the cores free when the run starts)",
          min=0, max=1024),
    Param("log", list, (), "experiment loggers, comma-separated: tensorboard, mlflow, or an installed observer plugin "
          "(docs/tracking.md); their options (--tensorboard-dir, --mlflow-uri, ...) go in the config's log table"),
)
RUN_PARAM = {p.name: p for p in RUN_PARAMS}

# `[codec]`: the run's update codecs (docs/architecture.md, "Codecs"); a spec is "int8", "topk:0.01",
# "backbone=int8,view=fp16" (modfl.core.codecspec). Part of the run's identity: a resume keeps them.
CODEC_PARAMS: tuple[Param, ...] = (
    Param("up", str, "none", "uplink codec: none, fp16, bf16, int8[:stochastic], topk:F (error feedback on), "
          "per module MODULE=CODEC, comma-separated"),
    Param("down", str, "none", "downlink codec (coded changes since the copy every receiver holds)"),
    Param("policy", str, "", "a module-aware codec policy (docs/architecture.md, Codecs): focus:HI/LO gives the "
          "modules the adaptive method picked codec HI and the rest LO (uplink)"),
)
# the flags that set them (`modfl train --codec int8 --down-codec fp16`): flag name -> [codec] key
CODEC_FLAGS: dict[str, str] = {"codec": "up", "down_codec": "down", "codec_policy": "policy"}
CODEC_FLAG_PARAMS: tuple[Param, ...] = tuple(
    Param(flag, str, None, p.help, nullable=True) for flag, key in CODEC_FLAGS.items()
    for p in CODEC_PARAMS if p.name == key)

# `[aggregate]`: the rule that turns a phase's accepted updates into the global change (docs/architecture.md, "Robust
# aggregation"; modfl.core.aggregator). Part of the run's identity when it is not the mean.
AGGREGATE_PARAMS: tuple[Param, ...] = (
    Param("rule", str, "mean", "aggregation rule: mean, clip:B | clip:median*K [:module], median, trimmed:B (per "
          "side), krum:F[:M]"),
)
AGGREGATE_FLAGS: dict[str, str] = {"aggregate": "rule"}


def _table_flag_help(p: Param) -> str:
    """A table key's help for its flag, naming the table's default (the flag's own default is "not given")."""
    shown = "none" if p.default is None else f"{p.default:g}" if isinstance(p.default, float) else p.default
    return f"{p.help} (default {shown})"


AGGREGATE_FLAG_PARAMS: tuple[Param, ...] = tuple(
    Param(flag, str, None, _table_flag_help(p), nullable=True) for flag, key in AGGREGATE_FLAGS.items()
    for p in AGGREGATE_PARAMS if p.name == key)
# `[attack]`: simulated hostile clients for robustness experiments, in-memory engine only (modfl.core.attack). Part of
# the run's identity when kind is not none.
ATTACK_PARAMS: tuple[Param, ...] = (
    Param("kind", str, "none", "simulated hostile clients (experiments, in-memory engine): none, scale:F (their "
          "honest update times F), signflip[:F] (times -F)"),
    Param("attackers", int, 1, "how many clients attack: ids 0..N-1", min=1),
)
ATTACK_FLAGS: dict[str, str] = {"attack": "kind", "attackers": "attackers"}
# `[privacy]`: user-level DP-FedAvg (docs/architecture.md, "Differential privacy"; modfl.core.privacy). Part of the
# run's identity when mode is not none.
PRIVACY_PARAMS: tuple[Param, ...] = (
    Param("mode", str, "none", "differential privacy: none, central (the server noises the sum of clipped updates) "
          "or local (each client noises its clipped update before upload)"),
    Param("noise_multiplier", float, 1.0, "DP noise multiplier z (sigma = z C)", min=0.0),
    Param("clip", float, 1.0, "DP clipping bound C on each client's whole upload (L2)", min=0.0),
    Param("delta", float, 1e-5, "DP delta at which epsilon is reported", min=0.0, max=1.0),
    Param("target_epsilon", float, None, "stop before a phase would take epsilon (at delta) past this",
          min=0.0, nullable=True),
)
PRIVACY_FLAGS: dict[str, str] = {"dp": "mode", "noise_multiplier": "noise_multiplier", "clip": "clip",
                                 "delta": "delta", "target_epsilon": "target_epsilon"}
PRIVACY_FLAG_PARAMS: tuple[Param, ...] = tuple(
    Param(flag, p.type, None, _table_flag_help(p), nullable=True, min=p.min, max=p.max)
    for flag, key in PRIVACY_FLAGS.items()
    for p in PRIVACY_PARAMS if p.name == key)
ATTACK_FLAG_PARAMS: tuple[Param, ...] = tuple(
    Param(flag, p.type, None, _table_flag_help(p), nullable=True, min=p.min) for flag, key in ATTACK_FLAGS.items()
    for p in ATTACK_PARAMS if p.name == key)
# every flag that sets a key of a table other than [run]: flag -> (table, key, the key's default)
TABLE_FLAGS: dict[str, tuple[str, str, object]] = {
    **{f: ("codec", k, "none") for f, k in CODEC_FLAGS.items()},
    **{f: ("aggregate", k, "mean") for f, k in AGGREGATE_FLAGS.items()},
    **{f: ("privacy", k, next(p.default for p in PRIVACY_PARAMS if p.name == k)) for f, k in PRIVACY_FLAGS.items()},
    **{f: ("attack", k, next(p.default for p in ATTACK_PARAMS if p.name == k)) for f, k in ATTACK_FLAGS.items()},
}

# [run] keys a resume may change. The transport cannot change the trajectory (replies are accumulated in client-id
# order whatever their arrival order), so a run may be resumed on another one; device and threads change float
# reduction order at most, and a resumed auto-thread run reuses its recorded count.
RESUME_MUTABLE = frozenset({"rounds", "eval_every", "budget_gb", "device", "transport", "threads", "log"})
# of those, the keys that do not change what a run computes at all (never compared when deciding a resume)
RESUME_NOT_COMPARED = frozenset({"name", "out", "device", "transport", "threads", "log"})

# `[log]`: options of the run's observers (docs/tracking.md). These two are modfl's own, set by `modfl experiment`
# so every logger can say which suite and method a run belongs to; each observer plugin declares its own beside them
# (`--mlflow-uri`). Never part of the run's identity: logging does not change what a run computes.
LOG_PARAMS: tuple[Param, ...] = (
    Param("suite", str, "", "the experiment suite this run belongs to (set by modfl experiment)"),
    Param("method", str, "", "the suite's method label of this run (set by modfl experiment)"),
)


def check_preset(mspec, preset: str | None) -> str:
    """The model's preset (its default when None); an unknown one is a one-line refusal naming the known ones."""
    preset = preset or mspec.default_preset
    if preset not in mspec.presets:
        raise ConfigError(f"unknown preset {preset!r} for model {mspec.name}; known presets: "
                          f"{', '.join(mspec.presets)}")
    return preset
