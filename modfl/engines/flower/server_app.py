"""The modfl ServerApp for a Flower deployment (`flwr run`): the whole modfl run inside the ServerApp's main function.

The run config (`flwr run APP CONNECTION --run-config ...`, defaults in `app/pyproject.toml`) names a modfl config
TOML on the ServerApp's machine (`config`), where the run directory goes (`out`), how long to wait for the SuperNodes
(`wait-nodes-s`) and for a phase's replies (`reply-timeout-s`, 0: no limit), and when a phase may close without some
nodes (`deadline-s`, `quorum`: the file drop's rule, `core/closing.py`). The loop, ledger, evaluation, checkpoints and
run directory are modfl's; only the clients' messages go through the SuperLink (docs/flower.md).

**Resume.** The loop checkpoints every round; the same `flwr run` command after a ServerApp or SuperLink restart finds
the unfinished run of the same config under `out` and continues it from its last checkpoint (`session.launch` with
that directory), ending as the uninterrupted run would.

**Failures.** A modfl error (`UserError`: a node that never came, a timeout, a refused update) ends the ServerApp with
its one line in the run's log and the run `failed` in `flwr ls`, without the traceback Flower would print.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from modfl.engines.flower import require_flower

require_flower()

from flwr.serverapp import ServerApp  # noqa: E402

from modfl.errors import UserError  # noqa: E402


def unfinished_run(out: Path, config: dict) -> Path | None:
    """The newest run directory under `out` that holds this config's run (same identity) and has no summary yet."""
    from modfl.core.rundir import config_hash
    from modfl.session import identity, resolve_config
    if not out.is_dir():
        return None
    want = config_hash(identity(config))
    for d in sorted((p for p in out.iterdir() if (p / "config.toml").is_file()), reverse=True):
        if (d / "summary.json").exists():
            continue
        try:
            stored = resolve_config({}, {}, d / "config.toml")
        except UserError:
            continue
        if config_hash(identity(stored)) == want:
            return d
    return None


def run_deployed(grid, config: dict, *, wait_nodes_s: float = 600.0, reply_timeout_s: float | None = None,
                 deadline_s: float = 0.0, quorum: int = 0, resume: bool = True) -> dict:
    """Run the federation `config` (resolved) with its clients on the Grid's nodes; returns the run's summary. The
    nodes' enrolled sample counts weigh (and cap) their updates; the server never reads client data. `resume`: an
    unfinished run of this config under [run] out is continued rather than started again."""
    from modfl.core.rundir import load_toml
    from modfl.core.threads import choose_threads
    from modfl.session import finish_run, launch, with_transport
    at = unfinished_run(Path(config["run"]["out"]), config) if resume else None
    config = dict(config, run=dict(config["run"]))
    if not config["run"].get("threads"):
        # the run's thread count, written into its config.toml and sent to every node: what makes the deployment
        # equal the same config.toml on the memory transport, whatever each machine's default (a resume keeps it)
        stored = load_toml(at / "config.toml")["run"].get("threads", 0) if at is not None else 0
        config["run"]["threads"] = int(stored or choose_threads(0))
    config = with_transport(config, "flower-deployment", wait_nodes_s=wait_nodes_s,
                            reply_timeout_s=reply_timeout_s or 0.0, deadline_s=deadline_s, quorum=quorum)
    if at is not None:
        print(f"[modfl] resuming {at} from its last checkpoint", flush=True)
    asm, run_dir = launch(config, at=at, link=grid)
    asm.federation.run()
    return finish_run(asm, run_dir)


class _OneLine(logging.Filter):
    """Flower logs a ServerApp's exception with its traceback; a modfl error is its own one line instead."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if isinstance(exc, UserError):
            record.msg, record.args, record.exc_info, record.exc_text = f"modfl run failed: {exc}", (), None, None
        return True


app = ServerApp()


@app.main()
def main(grid, context) -> None:
    from modfl.session import resolve_config
    flwr_log = logging.getLogger("flwr")
    if not any(isinstance(f, _OneLine) for f in flwr_log.filters):
        flwr_log.addFilter(_OneLine())
    rc = dict(context.run_config)
    if not rc.get("config"):
        raise UserError("give the modfl config: flwr run ... --run-config 'config=\"/abs/path/config.toml\"'")
    config = resolve_config({}, {}, Path(str(rc["config"])))
    if rc.get("out"):
        config["run"]["out"] = str(rc["out"])
    if "threads" in rc and int(rc["threads"]):
        config["run"]["threads"] = int(rc["threads"])
    timeout = float(rc.get("reply-timeout-s", 0) or 0)
    summary = run_deployed(grid, config, wait_nodes_s=float(rc.get("wait-nodes-s", 600)),
                           reply_timeout_s=timeout or None, deadline_s=float(rc.get("deadline-s", 0) or 0),
                           quorum=int(rc.get("quorum", 0) or 0), resume=bool(rc.get("resume", True)))
    print("modfl summary: " + json.dumps(summary), flush=True)
