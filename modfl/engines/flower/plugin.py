"""The `flower` transport plugin: `modfl train --transport flower` on Flower's Simulation Engine.

This module imports without flwr (so `modfl plugins` lists it either way); the factory checks for the extra first.
"""

from __future__ import annotations

from modfl.core.params import Param
from modfl.core.plugins import TransportSpec
from modfl.engines.flower import require_flower
from modfl.errors import ConfigError


def _flower_simulation(runners, context=None, cpus_per_client: float = 1.0, gpus_per_client: float = 0.0,
                       start_timeout_s: float = 300.0, reply_timeout_s: float = 0.0, verbose: bool = False):
    require_flower(simulation=True)
    if context is None:
        raise ConfigError("the flower transport needs the run's config (modfl train or modfl.train)")
    from modfl.engines.flower import simulation
    # `runners` are the in-process nodes the memory engine would use; under Flower each virtual node builds its own
    # from the config, so here they only serve to check that both sides see the same partition of the data
    return simulation.start(context.config, context.run_dir, context.client_samples,
                            cpus_per_client=cpus_per_client, gpus_per_client=gpus_per_client,
                            start_timeout_s=start_timeout_s, reply_timeout_s=reply_timeout_s or None,
                            verbose=verbose)


PLUGIN = TransportSpec(
    name="flower",
    description="Flower (flwr 1.42) Simulation Engine: every client a virtual node on Ray (extra modfl[flower])",
    factory=_flower_simulation,
    params=(
        Param("cpus_per_client", float, 1.0, "CPU cores Ray reserves per virtual client (how many train at once)",
              min=0.0),
        Param("gpus_per_client", float, 0.0, "GPU share Ray reserves per virtual client", min=0.0),
        Param("start_timeout_s", float, 300.0, "seconds to wait for the simulation and its nodes to start", min=1.0),
        Param("reply_timeout_s", float, 0.0, "seconds a phase may wait for the replies (0: no limit)", min=0.0),
        Param("verbose", bool, False, "show Flower's and Ray's own logs"),
    ),
)
