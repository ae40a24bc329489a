"""`modfl train --transport flower`: the run's clients as virtual nodes of Flower's Simulation Engine (Ray backend).

`run_simulation` blocks its caller while it drives the Ray actors, and runs the ServerApp in a thread of its own. The
modfl loop must stay where `modfl train` runs it, so `run_simulation` gets a thread here, and the ServerApp's main
function only hands its Grid over and then holds the simulation open until the transport is closed. The loop thus
drives the Grid from the ServerApp's lifetime exactly as the deployment ServerApp (`server_app.py`) does from inside it.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
import warnings
from pathlib import Path
from typing import Mapping

from modfl.engines.flower import require_flower

require_flower(simulation=True)

from flwr.serverapp import ServerApp  # noqa: E402

from modfl.engines.flower.server import FlowerTransport  # noqa: E402
from modfl.errors import UserError  # noqa: E402


class Simulation:
    """One `run_simulation` in a background thread; `grid()` waits for its ServerApp to start."""

    def __init__(self, num_nodes: int, cpus_per_client: float, gpus_per_client: float, verbose: bool = False):
        self._grids: queue.Queue = queue.Queue()
        self._release = threading.Event()
        self.error: BaseException | None = None
        server_app = ServerApp()

        @server_app.main()
        def _main(grid, context) -> None:
            self._grids.put(grid)
            self._release.wait()

        from modfl.engines.flower.client_app import app as client_app
        backend = {"client_resources": {"num_cpus": cpus_per_client, "num_gpus": gpus_per_client},
                   "init_args": {"include_dashboard": False}}
        if not verbose:
            # flwr logs every message at INFO (and run_simulation's deprecation at WARNING), Ray warns that a thread
            # cannot take SIGTERM and about a future default; modfl shows its own progress
            logging.getLogger("flwr").setLevel(logging.ERROR)
            logging.getLogger("ray").setLevel(logging.ERROR)
            os.environ.setdefault("RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO", "0")
            warnings.filterwarnings("ignore", category=FutureWarning, module=r"ray\.")

        def run() -> None:
            from flwr.simulation import run_simulation
            try:
                run_simulation(server_app, client_app, num_supernodes=num_nodes, backend_config=backend,
                               verbose_logging=verbose)
            except BaseException as e:     # reported to the loop by grid()
                self.error = e
            finally:
                self._grids.put(None)

        # a daemon thread, and a stop at interpreter exit before threads are joined: a run that fails in the loop must
        # not leave the process waiting on the simulation's worker threads
        self.thread = threading.Thread(target=run, name="modfl-flower-simulation", daemon=True)
        register = getattr(threading, "_register_atexit", None)
        if register is not None:
            register(self.stop)
        self.thread.start()

    def grid(self, timeout_s: float):
        try:
            g = self._grids.get(timeout=timeout_s)
        except queue.Empty:
            self.stop()
            raise UserError(f"Flower's simulation did not start within {timeout_s:g} s") from None
        if g is None:
            raise UserError(f"Flower's simulation failed to start: {self.error}")
        return g

    def stop(self, join_s: float = 60.0) -> None:
        self._release.set()
        if self.thread.is_alive() and threading.current_thread() is not self.thread:
            self.thread.join(join_s)


class SimulationTransport(FlowerTransport):
    """A FlowerTransport over its own Simulation; `close()` ends the simulation (and with it Ray)."""

    def __init__(self, sim: Simulation, grid, config: Mapping, num_clients: int, **kw):
        self.sim = sim
        try:
            super().__init__(grid, config, num_clients, **kw)
        except BaseException:
            sim.stop()
            raise

    def close(self) -> None:
        try:
            super().close()
        finally:
            self.sim.stop()


def start(config: Mapping, run_dir: Path | None, client_samples: Mapping[int, int], *, cpus_per_client: float,
          gpus_per_client: float, start_timeout_s: float, reply_timeout_s: float | None,
          verbose: bool, threads: int = 0) -> SimulationTransport:
    n = int(config["run"]["clients"])
    t0 = time.monotonic()
    sim = Simulation(n, cpus_per_client, gpus_per_client, verbose)
    grid = sim.grid(start_timeout_s)
    tr = SimulationTransport(sim, grid, config, n, log_dir=run_dir,
                             wait_nodes_s=max(1.0, start_timeout_s - (time.monotonic() - t0)),
                             reply_timeout_s=reply_timeout_s, threads=threads)
    for c, s in client_samples.items():
        if tr.samples.get(c) != int(s):
            tr.close()
            raise RuntimeError(f"Flower node of client {c} holds {tr.samples.get(c)} samples, the server's task "
                               f"{s}: the nodes built another partition of the data")
    return tr
