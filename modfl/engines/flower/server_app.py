"""The modfl ServerApp for a Flower deployment (`flwr run`): the whole modfl run inside the ServerApp's main function.

The run config (`flwr run APP CONNECTION --run-config ...`, defaults in `app/pyproject.toml`) names a modfl config
TOML on the ServerApp's machine (`config`), where the run directory goes (`out`) and how long to wait for the
SuperNodes (`wait-nodes-s`) and for a phase's replies (`reply-timeout-s`, 0: no limit). The loop, ledger, evaluation,
checkpoints and run directory are modfl's; only the clients' messages go through the SuperLink (docs/flower.md).
"""

from __future__ import annotations

import json
from pathlib import Path

from modfl.engines.flower import require_flower

require_flower()

from flwr.serverapp import ServerApp  # noqa: E402

from modfl.errors import UserError  # noqa: E402


def run_deployed(grid, config: dict, *, wait_nodes_s: float = 600.0, reply_timeout_s: float | None = None) -> dict:
    """Run the federation `config` (resolved) with its clients on the Grid's nodes; returns the run's summary. The
    nodes' enrolled sample counts weigh (and cap) their updates; the server never reads client data."""
    from modfl.session import finish_run, launch, with_transport
    config = with_transport(config, "flower-deployment", wait_nodes_s=wait_nodes_s,
                            reply_timeout_s=reply_timeout_s or 0.0)
    asm, run_dir = launch(config, link=grid)
    asm.federation.run()
    return finish_run(asm, run_dir)


app = ServerApp()


@app.main()
def main(grid, context) -> None:
    from modfl.session import resolve_config
    rc = dict(context.run_config)
    if not rc.get("config"):
        raise UserError("give the modfl config: flwr run ... --run-config 'config=\"/abs/path/config.toml\"'")
    config = resolve_config({}, {}, Path(str(rc["config"])))
    if rc.get("out"):
        config["run"]["out"] = str(rc["out"])
    timeout = float(rc.get("reply-timeout-s", 0) or 0)
    summary = run_deployed(grid, config, wait_nodes_s=float(rc.get("wait-nodes-s", 600)),
                           reply_timeout_s=timeout or None)
    print("modfl summary: " + json.dumps(summary), flush=True)
