"""`modfl train --transport filedrop`: the file-drop protocol on one machine, every client a separate process.

The run directory holds the server's state (`drop-server/`), the drop (`drop/`, or `--drop DIR`) and each client's
bundle and local state (`drop-clients/<name>/`, standing in for the robots' own disks). After publishing a phase's
work the server starts `modfl drop client` once per participant (one after another: they share the machine), then
collects the signed updates from the drop exactly as `modfl drop serve` does. So every strategy runs, and is tested,
through real files, signatures and separate processes.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from modfl.core.params import Param
from modfl.core.plugins import TransportSpec
from modfl.errors import ConfigError, UserError
from modfl.transports.filedrop.enrolment import enroll, init_server_state, load_server_state
from modfl.transports.filedrop.layout import DropLayout
from modfl.transports.filedrop.server import FileDropTransport, publish_config


def client_name(i: int) -> str:
    return f"c{i:03d}"


def _local_filedrop(runners, context=None, drop: str = "", deadline_s: float = 0.0, quorum: int = 0,
                    poll_s: float = 0.2):
    if context is None or context.run_dir is None:
        raise ConfigError("the filedrop transport needs a run directory (it keeps the drop and the clients there)")
    rd = Path(context.run_dir)
    layout = DropLayout(Path(drop) if drop else rd / "drop")
    state_dir = rd / "drop-server"
    n = len(context.client_samples)
    names = [client_name(i) for i in range(n)]
    if not (state_dir / "enrolment.json").exists():
        init_server_state(state_dir, drop=layout.root)
    st = load_server_state(state_dir)
    for i, name in enumerate(names):
        if name not in st.clients:
            enroll(state_dir, name, int(context.client_samples[i]), rd / "drop-clients" / name / "bundle",
                   drop=layout.root)
    st = load_server_state(state_dir)
    layout.create(names)
    publish_config(layout, st, context.config, names)
    device = context.config["run"]["device"]

    def spawn(who, r, p):            # p: a phase index, or "evaluation"
        for name in who:
            i = names.index(name)
            home = rd / "drop-clients" / name
            cmd = [sys.executable, "-m", "modfl.cli", "drop", "client", str(home / "bundle"), "--drop",
                   str(layout.root), "--state", str(home / "state"), "--shard", f"{i}/{n}", "--device", device,
                   "--quiet"]
            res = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
            if res.returncode != 0:
                tail = (res.stderr or res.stdout).strip().splitlines()[-1:] or ["(no output)"]
                raise UserError(f"client {name} failed in round {r} phase {p}: {tail[0]}")

    return FileDropTransport(layout, st, names, context.global_state, deadline_s=deadline_s or None,
                             quorum=quorum or None, poll_s=poll_s, spawn=spawn)


PLUGIN = TransportSpec(
    name="filedrop",
    description="signed safetensors files in a drop folder; with modfl train, every client a local process",
    factory=_local_filedrop,
    params=(
        Param("drop", str, "", "drop folder (default: RUN_DIR/drop)"),
        Param("deadline_s", float, 0.0, "close a phase this many seconds after its work was published, if a quorum "
              "answered (0: wait for everyone)", min=0.0),
        Param("quorum", int, 0, "updates needed to close a phase at its deadline (0: 1)", min=0),
        Param("poll_s", float, 0.2, "seconds between looks at the drop while waiting", min=0.0),
    ),
)
