"""In-memory transport: every client lives in this process and trains in turn, in client-id order.

Replies are produced one at a time and handed to the server immediately, so the server's accumulator streams them and
memory stays at the clients' local states plus a constant number of model-sized buffers.
"""

from __future__ import annotations

from typing import Iterator, Mapping, Sequence

import torch

from modfl.core.plugins import IN_PROCESS, TransportSpec
from modfl.core.transport import ClientRunner, PhaseWork, Reply, Transport


class MemoryTransport(Transport):
    def __init__(self, runners: Sequence[ClientRunner]):
        self.runners = {r.client_id: r for r in runners}

    def run_phase(self, work: PhaseWork) -> Iterator[Reply]:
        for cid in sorted(work.clients):
            yield self.runners[cid].work(work)

    def broadcast(self, clients: Sequence[int], tensors: Mapping[str, torch.Tensor]) -> None:
        for cid in clients:
            self.runners[cid].receive(tensors)

    def client_states(self):
        return {cid: r.saved_state() for cid, r in self.runners.items()}

    def client_models(self, round: int):
        return {cid: r.state for cid, r in self.runners.items()}

    def load_client_states(self, states) -> None:
        for cid, st in states.items():
            self.runners[cid].load_saved_state(st)


def _memory(nodes, context) -> MemoryTransport:
    return MemoryTransport(nodes)


PLUGIN = TransportSpec(
    name="memory",
    description="in-process clients, trained one after another (the default engine)",
    factory=_memory,
    kind=IN_PROCESS,
)
