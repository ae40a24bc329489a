"""`modfl drop ...`: a file-drop federation between machines that meet only through a synced folder.

    modfl drop init HOME [train options]        server: identity, configuration, the drop (HOME/drop or --drop)
    modfl drop enroll HOME CLIENT --samples N   server: a client's key pair; writes the bundle to hand to the robot
    modfl drop serve HOME [--once]              server: publish work, collect updates, aggregate (HOME/run)
    modfl drop client BUNDLE --drop DIR --data ROOT   robot: one idempotent step (--watch to keep going)
    modfl drop status HOME                      who submitted, who is late, what was quarantined
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from modfl.cliopts import parse_extra, run_options
from modfl.core.plugins import CommandSpec
from modfl.errors import ConfigError, UserError

app = typer.Typer(help="File-drop federation between offline robots.", no_args_is_help=True)
out = Console()
err = Console(stderr=True)
HOME_FILE = "drop-server.json"


def _log_line(msg: str) -> None:
    """One line of the server's log (stderr), never wrapped: a supervisor's journal keeps lines, not a terminal's
    width."""
    err.print(escape(msg), soft_wrap=True)


def _home(home: Path) -> dict:
    path = Path(home) / HOME_FILE
    if not path.is_file():
        raise UserError(f"{home}: not a file-drop server home (no {HOME_FILE}); create one with modfl drop init")
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise UserError(f"{path}: unreadable ({e}); restore it from a backup") from None


# [run] keys a drop federation decides itself: its run directory is HOME/run, its transport the drop
DROP_DECIDES = ("out", "transport")


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
@run_options(exclude=DROP_DECIDES)
def init(ctx: typer.Context,
         run: dict,
         home: Path = typer.Argument(..., help="server home directory (created)"),
         drop: Optional[Path] = typer.Option(None, help="the drop folder (default HOME/drop)"),
         config: Optional[Path] = typer.Option(None, "--config", help="TOML config (a run's config.toml works)"),
         strategy: Optional[str] = typer.Option(None), model: Optional[str] = typer.Option(None),
         preset: Optional[str] = typer.Option(None)) -> None:
    """Create a federation: the server's key, the resolved configuration (the run options of modfl train, and the
    plugins' own), the drop. The configuration gets every check modfl drop serve makes before it starts."""
    from modfl.core.rundir import dump_toml
    from modfl.session import resolve_config, validate
    from modfl.transports.filedrop.enrolment import init_server_state
    from modfl.transports.filedrop.layout import DropLayout
    home = Path(home)
    if (home / HOME_FILE).exists():
        raise UserError(f"{home}: already a file-drop server home; use it, or choose a new directory")
    flags = {"strategy": strategy, "model": model, "preset": preset, **run}
    cfg = resolve_config(flags, parse_extra(list(ctx.args)), config)
    validate(cfg, at=home / "run")
    drop_dir = Path(drop) if drop else home / "drop"
    home.mkdir(parents=True, exist_ok=True)
    st = init_server_state(home / "state", drop=drop_dir)
    DropLayout(drop_dir).create()
    (home / "config.toml").write_text(dump_toml(cfg))
    (home / HOME_FILE).write_text(json.dumps({"drop": str(drop_dir.resolve()), "federation": st.federation}))
    out.print(f"federation {st.federation}: server home {home}, drop {drop_dir}; enrol {cfg['run']['clients']} "
              f"client(s) with: modfl drop enroll {home} NAME --samples N")


@app.command()
def enroll(home: Path = typer.Argument(..., help="server home"),
           client: str = typer.Argument(..., help="client name (a-z, 0-9, _ and -)"),
           samples: int = typer.Option(..., help="the client's sample count: its weight, and the most it may claim"),
           bundle: Optional[Path] = typer.Option(None, help="where to write the bundle (default HOME/bundles/CLIENT)"),
           replace: bool = typer.Option(False, help="re-key a client already enrolled (its old bundle stops working)")
           ) -> None:
    """Enrol a client: its key pair and sample count; the bundle goes to the robot out of band, never via the drop."""
    from modfl.transports.filedrop.enrolment import enroll as do_enroll
    from modfl.transports.filedrop.layout import DropLayout
    info = _home(home)
    dest = Path(bundle) if bundle else Path(home) / "bundles" / client
    b = do_enroll(Path(home) / "state", client, samples, dest, drop=Path(info["drop"]), replace=replace)
    DropLayout(Path(info["drop"])).create([b.client])
    out.print(f"enrolled {b.client} ({b.samples} samples); hand {dest} to the robot and run there: "
              f"modfl drop client {dest} --drop DROP --data ROOT")


def _server(home: Path, once: bool, deadline: float | None, quorum: int | None, poll: float, quarantine=None):
    """The federation of HOME, started or continued through the one run start (`modfl.session.launch`)."""
    from modfl.session import launch, resolve_config, with_transport
    from modfl.transports.filedrop.enrolment import load_server_state
    from modfl.transports.filedrop.layout import DropLayout
    from modfl.transports.filedrop.plugin import DropLink
    from modfl.core.locks import lock_dir
    info = _home(home)
    lock_dir(Path(home), "drop server home")     # one server per home; a second gets the first one's pid
    st = load_server_state(Path(home) / "state")
    cfg = resolve_config({}, {}, Path(home) / "config.toml")
    names = sorted(st.clients)
    if len(names) != cfg["run"]["clients"]:
        raise UserError(f"{len(names)} client(s) enrolled, the federation expects {cfg['run']['clients']}; enrol the "
                        "rest with modfl drop enroll")
    link = DropLink(DropLayout(Path(info["drop"])), st, names, cfg, once=once, log=_log_line, quarantine=quarantine)
    cfg = with_transport(cfg, "filedrop-serve", deadline_s=deadline or 0.0, quorum=quorum or 0, poll_s=poll)
    return launch(cfg, at=Path(home) / "run", link=link)


@app.command()
def serve(home: Path = typer.Argument(..., help="server home"),
          once: bool = typer.Option(False, help="one idempotent step: do what can be done now, then exit"),
          deadline: Optional[float] = typer.Option(None, help="close a phase after this many seconds if a quorum "
                                                   "answered"),
          quorum: Optional[int] = typer.Option(None, help="updates needed to close at the deadline (default 1)"),
          poll: float = typer.Option(5.0, help="seconds between looks at the drop"),
          quarantine_files: Optional[int] = typer.Option(None, "--quarantine-files",
                                                         help="the most files the quarantine keeps, oldest removed "
                                                         "first (default 1000, or what this home last used)"),
          quarantine_mb: Optional[float] = typer.Option(None, "--quarantine-mb",
                                                        help="the most megabytes the quarantine keeps (default 1000, "
                                                        "or what this home last used)")) -> None:
    """Run the federation's server over the drop; writes the same run directory as modfl train (HOME/run).

    Without --once it is a service: a transient write error (a full disk, a read-only folder) is waited out and
    retried, one line per retry; with --once it is one line and exit 2."""
    from modfl.transports.filedrop.server import DropPending
    if quorum is not None and quorum < 1:
        raise ConfigError("--quorum must be >= 1")
    limits = _quarantine_limits(home, quarantine_files, quarantine_mb)
    try:
        summary, run_dir = _serve_once(home, deadline, quorum, poll, limits) if once else \
            _serve_retrying(home, deadline, quorum, poll, limits)
    except DropPending as p:
        out.print(f"waiting: {escape(str(p))}")
        return
    fe = summary.get("final_eval") or {}
    out.print(f"federation finished: {summary['rounds_completed']} rounds, {summary['gb_total']:.4f} GB; "
              f"run directory {run_dir}" + (f"; {h[0]} {h[1]:.2f}" if (h := _headline(summary, fe)) else ""))


def _quarantine_limits(home: Path, files: int | None, mb: float | None):
    """The quarantine's limits from the options; None where neither is given (the home's last, else the defaults)."""
    from modfl.transports.filedrop.quarantine import QuarantineBook, QuarantineLimits
    if files is not None and files < 1:
        raise ConfigError("--quarantine-files must be >= 1")
    if mb is not None and not mb > 0:
        raise ConfigError("--quarantine-mb must be > 0")
    if files is None and mb is None:
        return None
    _home(home)
    last = QuarantineBook(Path(home) / "state", None).limits
    return QuarantineLimits(max_files=files if files is not None else last.max_files,
                            max_bytes=int(mb * 1e6) if mb is not None else last.max_bytes)


def _serve_once(home: Path, deadline, quorum, poll, limits):
    from modfl.session import finish_run
    asm, run_dir = _server(home, True, deadline, quorum, poll, limits)
    asm.federation.run()
    return finish_run(asm, run_dir), run_dir


def _serve_retrying(home: Path, deadline, quorum, poll, limits, backoff=None):
    """The server as a service: on a transient write error (`faults.transient_os_error`) wait (`Backoff`: one line per
    retry, waits doubling up to 5 minutes) and start again from what is on disk, as a restart would: every step is
    idempotent and resumes from the last checkpoint, the kept updates and the drop, so nothing saved is lost."""
    from modfl.session import finish_run
    from modfl.transports.filedrop.faults import Backoff, transient_os_error
    backoff = backoff or Backoff(_log_line)
    while True:
        try:
            asm, run_dir = _server(home, False, deadline, quorum, poll, limits)
            asm.federation.run()
            return finish_run(asm, run_dir), run_dir
        except Exception as e:
            cause = transient_os_error(e)
            if cause is None:
                raise
            backoff.wait(cause, "the server could not write")


@app.command()
def client(bundle: Path = typer.Argument(..., help="the bundle from modfl drop enroll"),
           drop: Path = typer.Option(..., help="the drop folder as synced to this machine"),
           data: Optional[str] = typer.Option(None, help="this robot's own data (a GraspNet-format root)"),
           shard: Optional[str] = typer.Option(None, help="I/N: the I-th of N partitions of the federation's task "
                                               "data (simulation on one machine)"),
           state: Optional[Path] = typer.Option(None, help="local state directory (default BUNDLE/state)"),
           device: str = typer.Option("cpu"),
           threads: int = typer.Option(0, min=0, help="CPU threads for training (0: torch's default; a run that starts "
                                       "its clients itself passes its own count)"),
           watch: bool = typer.Option(False, help="keep going: look for new work every --poll seconds"),
           poll: float = typer.Option(10.0),
           quiet: bool = typer.Option(False, help="print nothing but errors")) -> None:
    """One idempotent client step: pick up work, train, publish the signed update, apply broadcasts, exit."""
    from modfl.transports.filedrop.client import ClientData, client_step, parse_shard, watch as watch_loop
    if (data is None) == (shard is None):
        raise ConfigError("give exactly one of --data ROOT (this robot's data) or --shard I/N")
    cd = ClientData(root=data, shard=parse_shard(shard) if shard else None)
    if threads:
        from modfl.core.threads import apply_threads
        apply_threads(threads)
    state_dir = Path(state) if state else Path(bundle) / "state"
    log = (lambda m: None) if quiet else (lambda m: out.print(escape(m), soft_wrap=True))
    if watch:
        watch_loop(bundle, drop, state_dir, cd, device, poll, log)
        return
    report = client_step(bundle, drop, state_dir, cd, device, log)
    if not quiet:
        out.print(f"{report['client']}: trained {len(report['trained'])} phase(s), applied "
                  f"{len(report['applied'])} broadcast(s)" +
                  (f", caught up on {len(report['skipped'])} phase(s) closed without it" if report["skipped"] else "") +
                  (f", sent its model for evaluation ({', '.join(report['models'])})" if report["models"] else "") +
                  (f"; waiting for {report['waiting']}" if report["waiting"] else ""))


def _phase_rows(home: Path, layout, st, done: int, rounds: int, finished: bool, limit: int = 6) -> list[tuple]:
    """(round, phase, name, state, {client: cell}) of the last `limit` published phases, oldest first.

    Read with `peek` (structure only, no signature check): the table informs the operator, the server itself never
    trusts it. A phase's state comes from its broadcast (closed) and the server's closure record (closed at the deadline);
    a client's cell from its outbox and the broadcast's participants."""
    from modfl.transports.filedrop.client import _EVAL, _client_events
    from modfl.transports.filedrop.message import Incomplete, Rejected, body_of, peek
    from modfl.transports.filedrop.quarantine import QuarantineBook
    book = QuarantineBook(Path(home) / "state", layout)
    rows = []
    for r, p in _client_events(layout)[-limit:]:
        if p == _EVAL:
            rows.append(_evaluation_row(layout, st, r, done, rounds, finished))
            continue
        try:
            wmeta = peek(layout.work_path(r, p))
            asked = set(body_of(wmeta).get("clients", []))
            name = wmeta.get("phase_name", "")
        except (Incomplete, Rejected, ValueError, KeyError):
            asked, name = set(st.clients), "?"
        try:
            participants = set(body_of(peek(layout.broadcast_path(r, p))).get("participants", asked))
            closed = True
        except (Incomplete, Rejected, ValueError, KeyError):
            participants, closed = set(), False
        closure = Path(home) / "state" / "closures" / f"r{r:04d}-p{p}.json"
        state = ("closed at deadline" if closure.exists() else "closed") if closed else "open"
        cells = {}
        for cid in sorted(st.clients):
            sent = layout.update_path(cid, r, p).exists()
            if cid not in asked:
                cells[cid] = "-"
            elif sent and cid not in participants and book.known(layout.update_path(cid, r, p), note=False):
                cells[cid] = "[red]refused (quarantined before)[/]"
            elif closed:
                cells[cid] = ("accepted" if cid in participants else
                              "[yellow]late, ignored[/]" if sent else "[yellow]absent[/]")
            else:
                cells[cid] = "submitted" if sent else "[yellow]waiting[/]"
        rows.append((r, p, name, state, cells))
    return rows


def _evaluation_row(layout, st, r: int, done: int, rounds: int, finished: bool) -> tuple:
    """The row of round r's evaluation request (iso: the server asks every robot for its own model).

    Complete once the server has gone past it (`done` rounds checkpointed, `finished` = the run's summary exists): it
    evaluates a round before checkpointing it, except the last round's closing evaluation, which comes after that
    checkpoint and before the summary."""
    from modfl.transports.filedrop.message import Incomplete, Rejected, body_of, peek
    try:
        asked = set(body_of(peek(layout.evaluate_path(r))).get("clients", []))
    except (Incomplete, Rejected, ValueError, KeyError):
        asked = set(st.clients)
    complete = finished or done > r + 1 or (done == r + 1 and r != rounds - 1)
    cells = {}
    for cid in sorted(st.clients):
        if cid not in asked:
            cells[cid] = "-"
        elif complete:
            cells[cid] = "model received"
        else:
            cells[cid] = "model sent" if layout.model_path(cid, r).exists() else "[yellow]waiting[/]"
    return (r, "eval", "evaluate", "complete" if complete else "open", cells)


def _headline(summary: dict, eval_line: dict) -> tuple[str, float] | None:
    """("<split> <metric>", value) of an evaluation in the task's vocabulary, as the run's summary records it."""
    from modfl.core.vocabulary import Vocabulary
    vocab = Vocabulary.from_json(summary.get("vocabulary"))
    return vocab.headline(eval_line) if vocab is not None else None


def _latest_score(run: Path) -> str | None:
    """The headline of the run's latest evaluation in the task's vocabulary (`plugins.run_vocabulary`: the one the
    run recorded, else the task's spec); None before the first evaluation or when the task's names are unknown."""
    from modfl.core.plugins import run_vocabulary
    from modfl.core.rundir import RunDir, load_toml, read_json
    rd = RunDir(run)
    if not rd.config.is_file():
        return None
    try:
        evals = [ln for ln in rd.read_metrics() if ln.get("type") == "eval"]
        vocab = run_vocabulary(read_json(rd.summary) if rd.summary.is_file() else None, load_toml(rd.config))
    except UserError as e:
        return f"run directory unreadable: {e}"
    head = vocab.headline(evals[-1]) if evals and vocab is not None else None
    if head is None:
        return None
    when = "before training" if evals[-1]["round"] < 0 else f"after round {evals[-1]['round']}"
    return f"latest score ({when}): {head[0]} {head[1]:.4g}"


@app.command()
def status(home: Path = typer.Argument(..., help="server home")) -> None:
    """Round and phase in progress, who submitted, who is late, and what was quarantined and why."""
    from modfl.core.rundir import load_toml
    from modfl.transports.filedrop.enrolment import load_server_state
    from modfl.transports.filedrop.layout import DropLayout
    from modfl.transports.filedrop.quarantine import QuarantineBook, list_quarantine
    info = _home(home)
    st = load_server_state(Path(home) / "state")
    layout = DropLayout(Path(info["drop"]))
    rounds = load_toml(Path(home) / "config.toml")["run"]["rounds"]
    latest = Path(home) / "run" / "checkpoints" / "latest.json"
    done = json.loads(latest.read_text())["next_round"] if latest.exists() else 0
    finished = (Path(home) / "run" / "summary.json").exists()
    out.print(f"federation {st.federation}: {done} of {rounds} round(s) complete" + (", finished" if finished else "")
              + f"; drop {layout.root}")
    score = _latest_score(Path(home) / "run")
    if score:
        out.print(escape(score), highlight=False)
    rows = _phase_rows(Path(home), layout, st, done, int(rounds), finished)
    if rows:
        t = Table(title="phases and evaluation requests (latest last)")
        for c in ("round", "phase", "name", "state", *sorted(st.clients)):
            t.add_column(c)
        for r, p, name, state, cells in rows:
            t.add_row(str(r), str(p), escape(name), state, *(cells[c] for c in sorted(st.clients)))
        out.print(t)
    else:
        out.print("no phase published yet (run modfl drop serve)")
    q = list_quarantine(layout)
    if q:
        qt = Table(title="quarantine")
        for c in ("file", "found at", "reason"):
            qt.add_column(c)
        for e in q:
            qt.add_row(escape(e.name), escape(e.file), escape(e.reason))
        out.print(qt)
    out.print(escape(QuarantineBook(Path(home) / "state", layout).status_line(q)), soft_wrap=True)


PLUGIN = CommandSpec(name="drop", description="file-drop federation between offline robots", typer_app=app)
