"""The Strategy / Phase contract (docs/architecture.md, "A round").

A Strategy is pure server-side logic: given what happened, it says what the next phase is. It does no I/O, no training
and no transport, so the same object drives the in-memory loop, the file drop and Flower, and can be unit-tested with
tensors alone.

Round r runs phases until `end_phase` returns None:

    phase = strategy.begin_round(r)
    while phase is not None:
        <server sends phase.download to the participants; they train phase.train for phase.local_epochs and upload
         their update for phase.upload; the server aggregates in client-id order and, if phase.apply, adds the weighted
         mean update to the global model; then it sends phase.broadcast_after of the new global model>
        phase = strategy.end_phase(r, phase, result)

Selections are module names of the model's partition. A strategy that works at a finer granularity (FedLAMA's
per-tensor "layers") may give explicit key tuples in the `*_keys` fields, which then override the module selection
for that direction; bytes are still attributed to the keys' modules in the ledger.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

from modfl.core.params import Configurable
from modfl.core.partition import ModulePartition


@dataclass(frozen=True)
class Phase:
    name: str
    train: tuple[str, ...]
    upload: tuple[str, ...]
    download: tuple[str, ...] = ()
    local_epochs: int = 1
    clients: tuple[int, ...] | None = None      # None = every client
    similarity: bool = False                    # compute S_m over the uploaded modules (their trainable parameters)
    similarity_buffers: bool = False            # S_m also covers the floating-point buffers (BatchNorm statistics)
    broadcast_after: tuple[str, ...] = ()
    apply: bool = True                          # add the aggregated update to the global model
    weighting: str = "samples"                  # "samples" (k_c = |D_c|/sum) or "uniform"
    download_keys: tuple[str, ...] | None = None
    upload_keys: tuple[str, ...] | None = None
    broadcast_keys: tuple[str, ...] | None = None
    train_keys: tuple[str, ...] | None = None
    # clients upload their tensors' values and the server forms dw_c = w_c - w (its own copy): needed when the clients'
    # copies of an uploaded key no longer share one base (FedLAMA's layers that stayed local for several rounds)
    upload_values: bool = False


@dataclass
class PhaseResult:
    """What the server learned from one phase (handed to `Strategy.end_phase`)."""
    round: int
    phase: Phase
    participants: tuple[int, ...]
    weights: dict[int, float]                       # normalised k_c over participants
    similarity: dict[str, float | None]             # S_m (empty if not requested); None = undefined (||G_m|| = 0)
    update: Mapping[str, Any]                       # aggregated update per key (torch tensors)
    key_sq_norm_weighted: dict[str, float] = field(default_factory=dict)
    key_sq_norm_mean: dict[str, float] = field(default_factory=dict)
    bytes_up: int = 0
    bytes_down: int = 0
    client_metrics: dict[int, dict[str, float]] = field(default_factory=dict)
    #: what a rule other than the mean reported (clipped / selected clients, its bound); empty for the mean
    aggregate: dict = field(default_factory=dict)


@dataclass(frozen=True)
class StrategyContext:
    """Facts a strategy may use: the partition and sizes, the federation size, the run length."""
    partition: ModulePartition
    module_bytes: Mapping[str, int]                 # travelling bytes per module
    key_bytes: Mapping[str, int]                    # travelling bytes per key
    key_module: Mapping[str, str]                   # travelling key -> module
    num_clients: int
    client_samples: Mapping[int, int]
    rounds: int
    local_epochs: int
    seed: int
    key_shapes: Mapping[str, tuple[int, ...]] = field(default_factory=dict)   # travelling key -> tensor shape

    @property
    def modules(self) -> tuple[str, ...]:
        return self.partition.names

    @property
    def model_bytes(self) -> int:
        return int(sum(self.module_bytes.values()))


@dataclass(frozen=True)
class CostEstimate:
    """Communication cost known before running: exact, or bounded when the strategy adapts."""
    low: int
    high: int
    exact: bool
    formula: str
    note: str = ""


class Strategy(Configurable, ABC):
    """Base class for strategies. Subclasses implement begin_round/end_phase; state must be JSON-serialisable.

    Parameters are declared once, as `Knob` class attributes (`modfl.core.params`): `Strategy.__init__(**values)`
    validates them and sets them as attributes, and `StrategySpec` derives the CLI flags and config keys from them.
    Keyword arguments that are not knobs (a subclass that still lists its parameters in `StrategySpec.params`) are kept
    in `self.params` as given.
    """

    #: iso-style strategies keep one model per client; evaluation then covers the clients' models.
    evaluates_clients: bool = False

    def __init__(self, **params: Any):
        knob_names = {p.name for p in self.declared_params()}
        declared = self.configure({k: v for k, v in params.items() if k in knob_names},
                                  f"strategy {type(self).__name__.lower()}")
        self.params = {**declared, **{k: v for k, v in params.items() if k not in knob_names}}
        self.ctx: StrategyContext | None = None

    def setup(self, ctx: StrategyContext) -> None:
        """Called once before round 0 (and on resume before load_state_dict); validate params against the model here."""
        self.ctx = ctx

    @abstractmethod
    def begin_round(self, r: int) -> Phase: ...

    @abstractmethod
    def end_phase(self, r: int, phase: Phase, result: PhaseResult) -> Phase | None: ...

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass

    def estimate_cost(self, ctx: StrategyContext) -> CostEstimate | None:
        """The communication cost of a whole run before it starts; None when the strategy cannot say."""
        return None

    def label(self) -> str:
        """Short method name as the paper writes it (t1, a2, m35, iso, ...)."""
        return type(self).__name__.lower()


def modules_bytes(ctx: StrategyContext, modules: Sequence[str]) -> int:
    return int(sum(ctx.module_bytes[m] for m in modules))
