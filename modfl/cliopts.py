"""Command-line options generated from declared parameters, for every command that starts or defines a run
(`modfl train`, `modfl drop init`): a run parameter added to `modfl.core.runparams.RUN_PARAMS` becomes a flag of each
of them, with its help, and is validated by the same `Param` as the config file's key - nothing to keep in step.
"""

from __future__ import annotations

import functools
import inspect
from typing import Any, Callable, Iterable, Optional

import typer

from modfl.core.params import Param
from modfl.core.runparams import (AGGREGATE_FLAG_PARAMS, ATTACK_FLAG_PARAMS, CODEC_FLAG_PARAMS, PRIVACY_FLAG_PARAMS,
                                  RUN_PARAMS)
from modfl.errors import ConfigError

_PREFIX = "run__"       # generated keyword names; they never clash with a command's own parameters


def _help(p: Param) -> str:
    bounds = []
    if p.min is not None:
        bounds.append(f">= {p.min:g}")
    if p.max is not None:
        bounds.append(f"<= {p.max:g}")
    facts = [] if "(default" in p.help or p.default in ("", ()) else [
        "default " + ("none" if p.default is None else repr(p.default) if isinstance(p.default, str) else f"{p.default:g}")]
    facts += bounds
    # parentheses, not brackets: typer's help is rich markup, where [...] would be taken for a style tag
    return f"{p.help} ({'; '.join(facts)})" if facts else p.help


def run_options(exclude: Iterable[str] = ()) -> Callable:
    """Decorate a typer command with one `--flag` per run parameter (all but `exclude`); the command receives them
    as `run: dict` (name -> value, None where the flag was not given); the codec flags (`--codec`, `--down-codec`,
    `--codec-policy`), `--aggregate`, the DP flags and `--attack`/`--attackers` arrive there too and
    `session.resolve_config` puts them in `[codec]`, `[aggregate]`, `[privacy]` and `[attack]`."""
    excluded = set(exclude)
    params = [p for p in (*RUN_PARAMS, *CODEC_FLAG_PARAMS, *AGGREGATE_FLAG_PARAMS, *PRIVACY_FLAG_PARAMS,
                          *ATTACK_FLAG_PARAMS)
              if p.name not in excluded]

    def deco(fn: Callable) -> Callable:
        sig = inspect.signature(fn)
        own = [q for q in sig.parameters.values() if q.name != "run"]
        generated = [inspect.Parameter(_PREFIX + p.name, inspect.Parameter.KEYWORD_ONLY,
                                       default=typer.Option(None, p.flag, help=_help(p), show_default=False),
                                       annotation=Optional[str if p.type is list else p.type]) for p in params]

        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any):
            run = {p.name: kwargs.pop(_PREFIX + p.name, None) for p in params}
            return fn(*args, run=run, **kwargs)
        wrapper.__signature__ = sig.replace(parameters=[*own, *generated])
        wrapper.__annotations__ = {k: v for k, v in getattr(fn, "__annotations__", {}).items() if k != "run"}
        return wrapper
    return deco


def parse_extra(args: list[str]) -> dict[str, Any]:
    """Plugin options given as --name value / --name=value / --flag / --no-flag (validated later by type)."""
    extra: dict[str, Any] = {}
    i = 0
    while i < len(args):
        a = args[i]
        if not a.startswith("--") or a == "--":
            raise ConfigError(f"unexpected argument {a!r}; options look like --name value")
        body = a[2:]
        if "=" in body:
            name, val = body.split("=", 1)
        elif i + 1 < len(args) and not args[i + 1].startswith("--"):
            name, val = body, args[i + 1]
            i += 1
        elif body.startswith("no-"):
            name, val = body[3:], "false"
        else:
            name, val = body, "true"
        extra[name.replace("-", "_")] = val
        i += 1
    return extra
