"""The file drop's two transports.

`filedrop` (`modfl train --transport filedrop`): the file-drop protocol on one machine, every client a separate
process. The run directory holds the server's state (`drop-server/`), the drop (`drop/`, or `--drop DIR`) and each
client's bundle and local state (`drop-clients/<name>/`, standing in for the robots' own disks). After publishing a
phase's work the server starts `modfl drop client` once per participant (one after another: they share the machine),
then collects the signed updates from the drop exactly as `modfl drop serve` does. So every strategy runs, and is
tested, through real files, signatures and separate processes.

`filedrop-serve` (`modfl drop serve HOME`): the same server for robots elsewhere; its link is the server's home
(`DropLink`: the drop, the enrolment, and how the operator wants it run).
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from modfl.core.closing import CLOSING_PARAMS
from modfl.core.params import Param
from modfl.core.plugins import REMOTE, SPAWNS, TransportSpec
from modfl.errors import ConfigError, UserError
from modfl.transports.filedrop.enrolment import ServerState, enroll, init_server_state, load_server_state
from modfl.transports.filedrop.layout import DropLayout
from modfl.transports.filedrop.server import FileDropTransport, publish_config

def client_name(i: int) -> str:
    return f"c{i:03d}"


def _enrol_local(context, layout: DropLayout, state_dir: Path, names: list[str]) -> ServerState:
    """The server state of a one-machine drop federation, with every client enrolled (idempotent)."""
    rd = Path(context.run_dir)
    if not (state_dir / "enrolment.json").exists():
        init_server_state(state_dir, drop=layout.root)
    st = load_server_state(state_dir)
    for i, name in enumerate(names):
        if name not in st.clients:
            enroll(state_dir, name, int(context.client_samples[i]), rd / "drop-clients" / name / "bundle",
                   drop=layout.root)
    return load_server_state(state_dir)


def _spawner(context, layout: DropLayout, names: list[str]) -> Callable:
    rd, n = Path(context.run_dir), len(names)
    device = context.config["run"]["device"]

    def spawn(who, r, p):            # p: a phase index, or "evaluation"
        for name in who:
            home = rd / "drop-clients" / name
            # the run's thread count travels on the command line (docs/architecture.md, "Threads")
            cmd = [sys.executable, "-m", "modfl.cli", "drop", "client", str(home / "bundle"), "--drop",
                   str(layout.root), "--state", str(home / "state"), "--shard", f"{names.index(name)}/{n}",
                   "--device", device, "--threads", str(context.threads), "--quiet"]
            res = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
            if res.returncode != 0:
                tail = (res.stderr or res.stdout).strip().splitlines()[-1:] or ["(no output)"]
                raise UserError(f"client {name} failed in round {r} phase {p}: {tail[0]}")
    return spawn


def _local_filedrop(context, drop: str = "", deadline_s: float = 0.0, quorum: int = 0, poll_s: float = 0.2):
    if context.run_dir is None:
        raise ConfigError("the filedrop transport needs a run directory (it keeps the drop and the clients there)")
    rd = Path(context.run_dir)
    layout = DropLayout(Path(drop) if drop else rd / "drop")
    names = [client_name(i) for i in range(len(context.client_samples))]
    st = _enrol_local(context, layout, rd / "drop-server", names)
    layout.create(names)
    publish_config(layout, st, context.config, names)
    return FileDropTransport(layout, st, names, context.global_state, deadline_s=deadline_s or None,
                             quorum=quorum or None, poll_s=poll_s, spawn=_spawner(context, layout, names))


@dataclass(frozen=True)
class DropLink:
    """What `modfl drop serve` holds: the drop, the server's enrolment, the client names in federation order, the
    federation's config as `modfl drop init` wrote it (what the robots are sent: the same bytes whichever serve
    options the operator gives), and how to run (`once`: one idempotent step; `log`: the operator's console)."""
    layout: DropLayout
    state: ServerState
    names: list[str]
    config: dict
    once: bool = False
    log: Callable[[str], None] | None = None
    quarantine: Any = None          # the quarantine's limits (QuarantineLimits), None: the home's last or defaults


def _serve(context, link: DropLink, deadline_s: float = 0.0, quorum: int = 0, poll_s: float = 5.0):
    publish_config(link.layout, link.state, link.config, link.names)
    return FileDropTransport(link.layout, link.state, link.names, context.global_state, deadline_s=deadline_s or None,
                             quorum=quorum or None, poll_s=poll_s, once=link.once, log=link.log,
                             quarantine=link.quarantine)


PLUGIN = TransportSpec(
    name="filedrop",
    description="signed safetensors files in a drop folder; with modfl train, every client a local process",
    factory=_local_filedrop,
    kind=SPAWNS,
    params=(Param("drop", str, "", "drop folder (default: RUN_DIR/drop)"), *CLOSING_PARAMS,
            Param("poll_s", float, 0.2, "seconds between looks at the drop while waiting", min=0.0)),
)

SERVE_PLUGIN = TransportSpec(
    name="filedrop-serve",
    description="the file drop's server for robots elsewhere (started by modfl drop serve HOME)",
    factory=_serve,
    kind=REMOTE,
    launcher="modfl drop serve HOME (after modfl drop init and enroll)",
    params=(*CLOSING_PARAMS, Param("poll_s", float, 5.0, "seconds between looks at the drop", min=0.0)),
)
