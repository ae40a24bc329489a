"""The Transport contract and the client-side runner.

A transport moves tensors and metadata between the server loop and the clients; it never decides anything. The server
calls `run_phase(work)` and iterates the replies in whatever order they arrive; the loop itself puts them into client-id
order before they reach the accumulator (a reply that arrives early is held), which is what keeps aggregation bitwise
independent of arrival order. A transport that answers in id order (the memory one) lets the loop stream with nothing
held. After aggregation the server calls `broadcast(...)`.

`ClientNode` is the client program, whatever the transport: it holds the client's own data, its local model state (on
disk when it has a state directory) and applies what the server sent, trains the phase's modules and returns its
update. The in-memory transport calls nodes in-process; the file drop runs one per robot (`modfl drop client`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, Mapping, Sequence

import torch
from torch import nn

from modfl.core.coding import ClientCoding, split_codec_state
from modfl.core.partition import ModulePartition
from modfl.core.seeding import derive_seed
from modfl.core.statedict import clone_state, delta
from modfl.core.trainer import local_update
from modfl.errors import TrainingDiverged


@dataclass(frozen=True)
class PhaseWork:
    """What the server asks of the participants in one phase."""
    round: int
    phase_index: int
    phase_name: str
    clients: tuple[int, ...]
    download: Mapping[str, torch.Tensor]      # tensors sent to every participant before training
    train_modules: tuple[str, ...]
    train_keys: tuple[str, ...] | None
    upload_keys: tuple[str, ...]
    local_epochs: int
    upload_values: bool = False               # reply carries values of upload_keys, not updates
    #: the exact tensors (name -> (shape, dtype)) a reply's update must hold: the upload keys themselves, or with a
    #: codec its coded groups (modfl.core.codec.expected_layout). Transports check replies against it before the
    #: loop decodes them; the download's and broadcast's own names say what they carry (values or coded changes).
    upload_layout: Mapping[str, tuple] | None = None
    #: with codecs, the server's decoding of a reply's update (what it will aggregate); raises CodecError for one that
    #: matches the layout but does not decode (a wrong key header, an index out of range). A transport that can refuse
    #: one client's reply without stopping the run (the file drop's quarantine) calls it; None without codecs.
    decode_upload: Callable[[Mapping[str, torch.Tensor]], dict] | None = field(default=None, compare=False, repr=False)


@dataclass
class Reply:
    client_id: int
    num_samples: int
    update: dict[str, torch.Tensor]
    seconds: float = 0.0
    metrics: dict[str, float] = field(default_factory=dict)


class Transport(ABC):
    @abstractmethod
    def run_phase(self, work: PhaseWork) -> Iterator[Reply]:
        """Deliver `work`, yield one reply per participant as it arrives (in id order streams best)."""

    @abstractmethod
    def broadcast(self, clients: Sequence[int], tensors: Mapping[str, torch.Tensor]) -> None:
        """Send tensors of the updated global model to clients (they overwrite their local copies). Called after every
        phase, with no tensors when the phase broadcasts nothing, so a transport can mark that the phase closed."""

    def client_states(self) -> dict[int, dict[str, torch.Tensor]] | None:
        """Clients' local states, when the transport can see them (in-process); used for checkpoints and iso eval."""
        return None

    def load_client_states(self, states: Mapping[int, Mapping[str, torch.Tensor]]) -> None:
        pass

    def resumed(self, next_round: int) -> None:
        """A resume continues the run from `next_round` (called before its checkpoint's client states are loaded):
        rounds from there on run again, though a killed process may have run some of them after its last checkpoint.
        A transport that logs per round drops what it logged of them, as the loop does with metrics.jsonl and the
        ledger."""

    def client_models(self, round: int) -> dict[int, dict[str, torch.Tensor]] | None:
        """Every client's own model as it stands after `round`, for a strategy that evaluates clients' models (iso) and
        for its final client models. Apart from `client_states`, which checkpoints call every round, this is asked for
        only when the models are needed, so a transport that must fetch them (a file drop: the robots publish them on
        request) moves them only then. In-process transports see them already."""
        return self.client_states()

    def close(self) -> None:
        """The run is over (`session.finish_run`): deliver what is still owed to the clients, release the engine."""

    def enrolled(self) -> Mapping[int, int] | None:
        """A remote transport's clients and the sample counts they enrolled with (a drop's enrolment, Flower nodes'
        hello): their weights, and the most each may claim. None: the session takes them from the task."""
        return None

    def absent(self) -> tuple[int, ...]:
        """Participants of the last `run_phase` that the transport gave up on (a file-drop deadline reached with a
        quorum): the loop then aggregates over those who answered, weights renormalised. Empty: everyone must answer."""
        return ()


@dataclass(frozen=True)
class TransportContext:
    """What a transport factory gets besides its own options (docs/architecture.md, "How a run is assembled"): the
    resolved config (client programs build their node from it), the run directory, the initial model's tensors
    (shapes and dtypes of updates), the run's thread count (handed to client programs it starts) and the clients'
    sample counts (None for a remote transport, which learns them from its clients' enrolment)."""
    config: Mapping[str, Any]
    run_dir: Any
    global_state: Mapping[str, torch.Tensor]
    threads: int
    client_samples: Mapping[int, int] | None = None


class ClientNode:
    """One client: its own data, its local model state and ClientUpdate. The server never holds one of these
    outside the in-memory engine; over a file drop each robot builds its own (modfl/transports/filedrop/client.py)."""

    def __init__(self, client_id: int, samples: Sequence[Any], collate: Callable, batch_size: int,
                 model: nn.Module, partition: ModulePartition, initial_state: Mapping[str, torch.Tensor],
                 run_seed: int, lr: float = 1e-3, device: str = "cpu", coding: ClientCoding | None = None,
                 privacy: Any = None, attack: Any = None):
        self.client_id = client_id
        self.samples = samples
        self.collate = collate
        self.batch_size = batch_size
        self.model = model            # shared scratch module: its weights are loaded from `state` before each phase
        self.partition = partition
        self.state = clone_state(initial_state)
        self.run_seed = run_seed
        self.lr = lr
        self.device = device
        # codecs (docs/architecture.md, "Codecs"): the mirror of the server's model and error-feedback residuals
        self.coding = coding
        # local DP (core/privacy.py: LocalNoise): the upload is clipped and noised here, before it is encoded
        self.privacy = privacy
        # a simulated hostile client (core/attack.py, experiments only): what it sends instead of its honest upload
        self.attack = attack

    @property
    def num_samples(self) -> int:
        return len(self.samples)

    def receive(self, tensors: Mapping[str, torch.Tensor]) -> None:
        """Apply a downlink (values, or a codec's coded changes)."""
        if self.coding is not None:
            self.coding.receive(tensors, self.state, f"client {self.client_id}: downlink")
            return
        for k, v in tensors.items():
            self.state[k].copy_(v)

    def saved_state(self) -> dict[str, torch.Tensor]:
        """Everything the client must keep across a restart: its model state and, with codecs, their state."""
        if self.coding is None:
            return self.state
        return {**self.state, **self.coding.state_dict()}

    def load_saved_state(self, saved: Mapping[str, torch.Tensor]) -> None:
        model, codec = split_codec_state(saved)
        for k, v in model.items():
            self.state[k].copy_(v)
        if self.coding is not None:
            self.coding.load_state_dict(codec)

    def work(self, w: PhaseWork) -> Reply:
        self.receive(w.download)
        before = {k: self.state[k].clone() for k in w.upload_keys}
        self.model.load_state_dict(self.state, strict=True)
        seed = derive_seed(self.run_seed, "client-update", w.round, w.phase_index, self.client_id)
        try:
            stats = local_update(self.model, self.partition, self.samples, self.collate, w.train_modules,
                                 w.local_epochs, self.batch_size, seed, lr=self.lr, device=self.device,
                                 train_keys=w.train_keys)
        except TrainingDiverged as e:
            raise TrainingDiverged(f"round {w.round} phase {w.phase_name}: client {self.client_id}: {e}") from None
        after = {k: v.detach().to("cpu") for k, v in self.model.state_dict().items()}
        # the client keeps everything it trained (and its own integer buffers) as its local state
        for k, v in after.items():
            self.state[k].copy_(v)
        upd = ({k: self.state[k].clone() for k in w.upload_keys} if w.upload_values
               else delta(after, before, w.upload_keys))
        if self.privacy is not None and w.upload_keys:
            upd = self.privacy.privatize(upd, w.upload_keys, derive_seed(self.run_seed, "dp-local", w.round,
                                                                         w.phase_index, self.client_id))
        if self.attack is not None and w.upload_keys:
            upd = self.attack.apply(upd, before if w.upload_values else None)
        if self.coding is not None:
            upd = self.coding.encode_upload(upd, w.upload_keys, w.upload_values, w.train_modules,
                                            (self.run_seed, "up", w.round, w.phase_index, self.client_id))
        m = dict(stats.metrics)
        m["loss"] = stats.mean_loss
        m["steps"] = stats.steps
        return Reply(self.client_id, self.num_samples, upd, stats.seconds, m)


#: the earlier name (plugins and tests written against 0.1 use it)
ClientRunner = ClientNode
