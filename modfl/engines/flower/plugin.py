"""The `flower` transport plugin: `modfl train --transport flower` on Flower's Simulation Engine.

This module imports without flwr (so `modfl plugins` lists it either way); the factory checks for the extra first.
"""

from __future__ import annotations

from modfl.core.closing import CLOSING_PARAMS, Closing
from modfl.core.params import Param
from modfl.core.plugins import REMOTE, SPAWNS, TransportSpec
from modfl.engines.flower import require_flower


def _flower_simulation(context, cpus_per_client: float = 1.0, gpus_per_client: float = 0.0,
                       start_timeout_s: float = 300.0, reply_timeout_s: float = 0.0, verbose: bool = False):
    require_flower(simulation=True)
    from modfl.engines.flower import simulation
    # each virtual node builds its own ClientNode from the config; the sample counts only check that both sides see
    # the same partition of the data
    return simulation.start(context.config, context.run_dir, context.client_samples,
                            cpus_per_client=cpus_per_client, gpus_per_client=gpus_per_client,
                            start_timeout_s=start_timeout_s, reply_timeout_s=reply_timeout_s or None,
                            verbose=verbose, threads=context.threads)


def _flower_deployment(context, link, wait_nodes_s: float = 600.0, reply_timeout_s: float = 0.0,
                       deadline_s: float = 0.0, quorum: int = 0, poll_s: float = 1.0):
    """`link`: the Grid the deployment's ServerApp was handed (its SuperLink connection)."""
    require_flower()
    from modfl.engines.flower.server import FlowerTransport
    return FlowerTransport(link, context.config, int(context.config["run"]["clients"]), log_dir=context.run_dir,
                           wait_nodes_s=wait_nodes_s, reply_timeout_s=reply_timeout_s or None, poll_s=poll_s,
                           closing=Closing.of(deadline_s, quorum), threads=context.threads)


REPLY_TIMEOUT = Param("reply_timeout_s", float, 0.0, "seconds a phase may wait for the replies before the run fails "
                      "(0: no limit)", min=0.0)

PLUGIN = TransportSpec(
    name="flower",
    description="Flower (flwr 1.42) Simulation Engine: every client a virtual node on Ray (extra modfl[flower])",
    factory=_flower_simulation,
    kind=SPAWNS,
    params=(
        Param("cpus_per_client", float, 1.0, "CPU cores Ray reserves per virtual client (how many train at once)",
              min=0.0),
        Param("gpus_per_client", float, 0.0, "GPU share Ray reserves per virtual client", min=0.0),
        Param("start_timeout_s", float, 300.0, "seconds to wait for the simulation and its nodes to start", min=1.0),
        REPLY_TIMEOUT,
        Param("verbose", bool, False, "show Flower's and Ray's own logs"),
    ),
)

DEPLOYMENT_PLUGIN = TransportSpec(
    name="flower-deployment",
    description="a Flower deployment's SuperNodes (the modfl ServerApp under flwr run; extra modfl[flower])",
    factory=_flower_deployment,
    kind=REMOTE,
    launcher="flwr run (the modfl Flower App, docs/flower.md)",
    params=(Param("wait_nodes_s", float, 600.0, "seconds to wait for every SuperNode to connect", min=1.0),
            REPLY_TIMEOUT, *CLOSING_PARAMS,
            Param("poll_s", float, 1.0, "seconds between looks for the nodes' replies", min=0.01)),
)
