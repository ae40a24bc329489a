"""modfl command line. Thin: parse, call the library, print.

User errors (`modfl.errors.UserError`) print one line and exit 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import click
import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from modfl.cliopts import parse_extra, run_options
from modfl.errors import ConfigError, UserError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="modfl: module-wise federated learning for multi-module robot models.")
out = Console()
err = Console(stderr=True)


def _plugin_help(strategy: str | None, model: str | None, transport: str | None = None) -> None:
    from modfl.core import plugins
    from modfl.core.runparams import DEFAULT_MODEL, DEFAULT_STRATEGY, RUN_PARAM
    from modfl.session import plugin_params
    s, m = strategy or DEFAULT_STRATEGY, model or DEFAULT_MODEL
    try:
        groups = plugin_params(s, m, transport)
        mspec = plugins.load("models", m)
    except UserError as e:
        err.print(f"[red]error:[/] {escape(str(e))}")
        raise typer.Exit(2)
    tr = transport or RUN_PARAM["transport"].default
    t = Table(title=f"options of strategy {s!r}, model {m!r} (presets: {', '.join(mspec.presets)}), its task and "
                    f"transport {tr!r}")
    for c in ("from", "option", "type", "default", "help"):
        t.add_column(c)
    for sec, params in groups.items():
        for p in params:
            t.add_row(sec, p.flag, p.type.__name__, "-" if p.default is None else str(p.default), p.help)
    out.print(t)


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True},
             add_help_option=False)
@run_options()
def train(
    ctx: typer.Context,
    run: dict,
    strategy: Optional[str] = typer.Option(None, help="strategy plugin (fedavg, iso, static, adaptive, ...)"),
    model: Optional[str] = typer.Option(None, help="model plugin"),
    preset: Optional[str] = typer.Option(None, help="model preset"),
    config: Optional[Path] = typer.Option(None, "--config", help="TOML config file (a run's config.toml works)"),
    resume: Optional[Path] = typer.Option(None, "--resume", help="resume the run in RUN_DIR from its last checkpoint"),
    as_json: bool = typer.Option(False, "--json", help="print the summary as JSON on stdout"),
    show_help: bool = typer.Option(False, "--help", "-h", help="show this help (with --strategy/--model: their options)"),
) -> None:
    """Train a federation. Every run parameter is a flag (below); strategy, model, task and transport options (e.g.
    --zeta, --phi, --samples-per-client, --cpus-per-client) are accepted as extra flags: `--help --transport flower`
    lists a transport's own."""
    if show_help:
        out.print(ctx.get_help())
        _plugin_help(strategy, model, run.get("transport"))
        raise typer.Exit(0)
    global _run_dir
    from modfl.reporting.progress import RunDisplay
    from modfl.session import finish_run, resolve_config, resume_run, start_run

    extra = parse_extra(list(ctx.args))     # the plugins' own options (--zeta, --modules, --phi, ...)
    flags = {"strategy": strategy, "model": model, "preset": preset, **run}
    display = RunDisplay(out if not as_json else err, quiet=as_json)
    if resume is not None:
        if config is not None:
            raise ConfigError("--resume takes the run's own config.toml; do not pass --config with it")
        asm, run_dir = resume_run(resume, flags, extra, observers=[display])
    else:
        asm, run_dir = start_run(resolve_config(flags, extra, config), observers=[display])
    _run_dir = run_dir          # for the resume hint if the run is interrupted
    asm.federation.run()        # the display is an observer: its progress bar lasts from run_start to close
    # the same ending as modfl.train(): final model and ledger, summary.json, the observers' run end
    summary = finish_run(asm, run_dir)
    if as_json:
        sys.stdout.write(json.dumps(summary) + "\n")
    else:
        display.summary(summary)


def _cost_privacy(dp: str | None, z: float, delta: float):
    """The `PrivacySpec` `modfl cost --dp` predicts for (None without --dp); bad values are one line."""
    if not dp:
        return None
    from modfl.core.privacy import PrivacySpec
    from modfl.privacy.accountant import check_available
    spec = PrivacySpec.from_table({"mode": dp, "noise_multiplier": z, "delta": delta})
    check_available()
    return spec


def _add_epsilon(rows: list[dict], privacy, target: float | None = None) -> None:
    """Each row's epsilon at delta from its predicted releases, with the accountant a run uses; with `target`, also
    the noise multiplier that ends the run exactly within that epsilon."""
    if privacy is None:
        return
    from modfl.privacy.accountant import epsilon, noise_for_epsilon
    for r in rows:
        if "dp_releases" in r:
            r["epsilon"] = epsilon(privacy.noise_multiplier, r["dp_releases"], privacy.delta)
            if target is not None:
                r["noise_for_target"] = noise_for_epsilon(target, r["dp_releases"], privacy.delta)


def _print_cost(rows: list[dict], privacy, target_epsilon: float | None, clients: int, rounds: int) -> None:
    """`modfl cost`'s table, its footnotes and each method's predicted epsilon."""
    t = Table(title=f"communication cost, n={clients}, R={rounds} (GB = 1e9 bytes)")
    for c in ("method", "strategy", "GB", "bytes", "", "formula"):
        t.add_column(c, justify="right" if c in ("GB", "bytes") else "left")
    notes: dict[str, list] = {}           # note text -> [number, methods]: one footnote per distinct note
    for r in rows:
        if r["bytes_low"] is None:
            t.add_row(escape(r["method"]), escape(r["strategy"]), "-", "-", "", escape(r["note"]))
            continue
        b = f"{r['bytes_low']:,}" if r["exact"] else f"{r['bytes_low']:,} .. {r['bytes_high']:,}"
        g = f"{r['gb_low']:.4f}" if r["exact"] else f"{r['gb_low']:.4f} .. {r['gb_high']:.4f}"
        mark = ""
        if r["note"]:
            entry = notes.setdefault(r["note"], [len(notes) + 1, []])
            entry[1].append(r["method"])
            mark = f"[{entry[0]}]"
        t.add_row(escape(r["method"]), escape(r["strategy"]), g, b, "exact" if r["exact"] else f"bound {mark}",
                  escape(r["formula"]))
    out.print(t)
    for text, (num, methods) in notes.items():
        out.print(escape(f"[{num}] {', '.join(methods)}: {text}"), highlight=False)
    for r in rows if privacy is not None else ():
        if "epsilon" in r:
            out.print(escape(f"{r['method']}: {r['dp_releases']} Gaussian releases (--dp {privacy.mode}, z = "
                             f"{privacy.noise_multiplier:g}): epsilon {r['epsilon']:.3f} at delta {privacy.delta:g}"
                             + (f"; z = {r['noise_for_target']:.4f} ends it at epsilon {target_epsilon:g}"
                                if "noise_for_target" in r else "")),
                      highlight=False)


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def cost(
    ctx: typer.Context,
    model: Optional[str] = typer.Option(None, help="model plugin"),
    preset: Optional[str] = typer.Option(None, help="model preset"),
    clients: int = typer.Option(20, help="number of clients n"),
    rounds: int = typer.Option(10, help="rounds R"),
    strategy: Optional[list[str]] = typer.Option(None, help="methods to estimate: a strategy name or a paper label "
                                                 "(t2, a3, m35; default: the paper's set)"),
    seed: int = typer.Option(0, help="run seed (for strategies whose plan depends on it, e.g. FedLAMA's cohorts)"),
    codec: Optional[str] = typer.Option(None, "--codec", help="uplink codec, as modfl train takes it (int8, "
                                        "topk:0.01, backbone=int8,view=fp16)"),
    down_codec: Optional[str] = typer.Option(None, "--down-codec", help="downlink codec"),
    codec_policy: Optional[str] = typer.Option(None, "--codec-policy", help="module-aware uplink policy "
                                               "(focus:HI/LO)"),
    dp: Optional[str] = typer.Option(None, "--dp", help="central or local: also predict epsilon (docs/"
                                     "architecture.md, Differential privacy)"),
    noise_multiplier: float = typer.Option(1.0, "--noise-multiplier", help="DP noise multiplier z"),
    delta: float = typer.Option(1e-5, "--delta", help="DP delta at which epsilon is predicted"),
    target_epsilon: Optional[float] = typer.Option(None, "--target-epsilon", help="with --dp: also the noise "
                                                   "multiplier z at which each method's whole run ends at this "
                                                   "epsilon (for a suite's fixed z)"),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Dry run: communication cost of each method from the model's partition (bytes and GB = 1e9 bytes). Strategy
    options are accepted as in modfl train (e.g. --phi 3, --clients-per-round 5). With --codec / --down-codec the
    figures are the bytes the ledger will bill, by planning the run's phases (exact for fixed plans). With --dp the
    run's Gaussian releases and epsilon at --delta are predicted too (and, with --target-epsilon, the z that reaches
    it at the run's end)."""
    from modfl.reporting.cost import estimate_methods
    if target_epsilon is not None and dp is None:
        raise ConfigError("--target-epsilon needs --dp central or --dp local (the releases depend on the mode)")
    table = {k: v for k, v in (("up", codec), ("down", down_codec), ("policy", codec_policy)) if v}
    privacy = _cost_privacy(dp, noise_multiplier, delta)
    rows = estimate_methods(model, preset, clients, rounds, strategy, parse_extra(list(ctx.args)), seed,
                            codec=table or None, privacy=privacy)
    _add_epsilon(rows, privacy, target_epsilon)
    if as_json:
        sys.stdout.write(json.dumps(rows) + "\n")
        return
    _print_cost(rows, privacy, target_epsilon, clients, rounds)


@app.command()
def models(
    name: Optional[str] = typer.Argument(None, help="model plugin (omit to list models)"),
    preset: Optional[str] = typer.Option(None, help="preset"),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """The partition table of a model: index, module, parameters, buffers, bytes (what --modules refers to)."""
    from modfl.core import plugins
    from modfl.core.partition import parameter_keys
    from modfl.core.runparams import check_preset
    if name is None:
        t = Table(title="models")
        for c in ("name", "task", "presets", "description"):
            t.add_column(c)
        for n in plugins.names("models"):
            try:
                s = plugins.load("models", n)
                t.add_row(escape(n), escape(s.task), escape(", ".join(s.presets)), escape(s.description))
            except UserError as e:
                t.add_row(escape(n), "-", "-", f"[red]{escape(str(e))}[/]")
        out.print(t)
        return
    spec = plugins.load("models", name)
    preset = check_preset(spec, preset)
    model = spec.factory(preset)
    part = model.partition()
    rows = part.sizes(model.state_dict(), parameter_keys(model))
    total = {c: sum(r[c] for r in rows) for c in ("parameters", "buffers", "bytes")}
    trainable = sum(p.numel() for p in model.parameters())
    if as_json:
        sys.stdout.write(json.dumps({"model": name, "preset": preset, "modules": rows, "total": total,
                                     "trainable_parameters": trainable}) + "\n")
        return
    t = Table(title=f"{name} ({preset}): {trainable:,} trainable parameters")
    for c in ("index", "module", "parameters", "buffers", "bytes", "MB"):
        t.add_column(c, justify="right" if c != "module" else "left")
    for r in rows:
        t.add_row(str(r["index"]), r["module"], f"{r['parameters']:,}", f"{r['buffers']:,}", f"{r['bytes']:,}",
                  f"{r['bytes'] / 1e6:.3f}")
    t.add_row("", "total", f"{total['parameters']:,}", f"{total['buffers']:,}", f"{total['bytes']:,}",
              f"{total['bytes'] / 1e6:.3f}")
    out.print(t)
    out.print("parameters: trainable parameters (what S_m measures); buffers: floating-point buffers (BatchNorm "
              "statistics), which travel and are averaged too; bytes: everything that travels. Integer buffers stay "
              "on each client.")


@app.command(name="plugins")
def plugins_cmd(as_json: bool = typer.Option(False, "--json"),
                verbose: bool = typer.Option(False, "--verbose", "-v", help="show the traceback of each broken plugin")
                ) -> None:
    """List plugins: group, name, distribution, version, and the load error (file:line) of a broken one."""
    from modfl.core import plugins
    rows = plugins.inspect_all()
    if as_json:
        sys.stdout.write(json.dumps([{"group": r.group, "name": r.name, "distribution": r.distribution,
                                      "version": r.version, "error": r.error, "description": r.description}
                                     for r in rows]) + "\n")
        return
    t = Table(title="modfl plugins")
    for c in ("group", "name", "distribution", "version", "status"):
        t.add_column(c)
    for r in rows:
        t.add_row(r.group, escape(r.name), escape(r.distribution), escape(r.version),
                  f"[red]error: {escape(r.error)}[/]" if r.error else escape(r.description))
    out.print(t)
    if verbose:
        for r in rows:
            if r.error and r.detail:
                err.print(f"--- {r.group} {escape(r.name)} ---")
                err.print(escape(r.detail), highlight=False)


def _mount_commands() -> None:
    """Commands contributed through the `modfl.commands` entry-point group (the GPD task's data/eval/... and any
    plugin's). A broken one is left out here; `modfl plugins` shows its error."""
    from modfl.core import plugins
    taken = {c.name for c in app.registered_commands} | {g.name for g in app.registered_groups}
    for name in plugins.names("commands"):
        if name in taken:
            continue
        try:
            spec = plugins.load("commands", name)
        except UserError:
            continue
        if spec.command is not None:  # a single command: a positional argument cannot sit on a group
            app.command(name=name, help=spec.description)(spec.command)
        else:
            app.add_typer(spec.typer_app, name=name, help=spec.description)


_run_dir: Optional[Path] = None   # the run directory of the training in progress, if any


def _error(msg: str) -> None:
    err.print(f"[red]error:[/] {escape(msg)}", highlight=False, soft_wrap=True)


def _interrupted() -> int:
    """The one line and exit status of an interrupted command: Ctrl-C 130, SIGTERM 143 (128 + signal number)."""
    import signal
    from modfl.core.interrupts import received
    term = received() == signal.SIGTERM
    what = "terminated" if term else "interrupted"
    if _run_dir is not None and (Path(_run_dir) / "checkpoints" / "latest.json").exists():
        err.print(escape(f"{what}; the last completed round is checkpointed: resume with "
                         f"modfl train --resume {_run_dir}"), highlight=False, soft_wrap=True)
    elif _run_dir is not None:
        err.print(escape(f"{what} before the first round completed (nothing is checkpointed yet); "
                         f"modfl train --resume {_run_dir} starts it over"), highlight=False, soft_wrap=True)
    else:
        err.print(what, highlight=False)
    return 143 if term else 130


def main() -> None:
    # no OpenMP wait policy is forced: PASSIVE made a 2-thread step 4x slower on a quiet machine, and beside a busy
    # process it is the thread count (auto: the free cores) that keeps a step near its quiet time, not the policy
    # (docs/BENCHMARKS.md, loaded machine)
    from modfl.core.interrupts import signals_as_interrupts
    try:
        _mount_commands()       # inside: a Ctrl-C while the plugins' commands import is one line too
        # standalone_mode=False: click returns the exit code of typer.Exit instead of exiting, so it is passed on;
        # SIGTERM (systemd, docker stop, schedulers) takes Ctrl-C's path instead of killing the process mid-write
        with signals_as_interrupts():
            rc = app(standalone_mode=False)
    except UserError as e:
        _error(str(e))
        sys.exit(e.exit_code)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except (typer.Abort, click.exceptions.Abort, KeyboardInterrupt):
        sys.exit(_interrupted())
    except click.exceptions.ClickException as e:  # usage errors (bad option value, missing argument): one line, exit 2
        msg = e.format_message() if hasattr(e, "format_message") else str(e)
        _error(" ".join(msg.split()))
        sys.exit(getattr(e, "exit_code", 2) or 2)
    except OSError as e:
        line = os_error_line(e)
        if line is None:      # not the machine's doing (a bad file descriptor, a socket error): a bug, keep it
            raise
        _error(line)
        sys.exit(2)
    if rc == 130:   # typer turns Ctrl-C into Exit(130), returned (not raised) when not standalone
        rc = _interrupted()
    sys.exit(rc if isinstance(rc, int) else 0)


# what the machine or the user's paths can cause; anything else (EBADF, EINVAL, ...) points at a bug
_ENVIRONMENT_ERRNOS = {"ENOSPC", "EDQUOT", "EACCES", "EPERM", "EROFS", "ENOTDIR", "EISDIR", "ENAMETOOLONG", "ENOENT",
                       "EEXIST", "ENOTEMPTY", "EMFILE", "ENFILE", "ENOMEM", "EIO", "EXDEV", "ELOOP", "EBUSY"}


def os_error_line(e: OSError) -> Optional[str]:
    """One line for an OS error the user or the machine caused (full disk, permissions, a path that is a file), or
    None for the rest."""
    import errno as _errno
    name = _errno.errorcode.get(e.errno or -1)
    if name not in _ENVIRONMENT_ERRNOS:
        return None
    where = " -> ".join(str(f) for f in (e.filename, e.filename2) if f is not None)
    msg = f"{where}: {e.strerror or name}" if where else (e.strerror or name)
    if name in ("ENOSPC", "EDQUOT"):
        hint = "free some space"
        if _run_dir is not None:
            hint += f", then resume with modfl train --resume {_run_dir} (the last completed round is kept)"
        msg += f"; {hint}"
    return msg


if __name__ == "__main__":
    main()
