"""CommLedger: bytes actually moved, per round x phase x direction x module x client.

The accounting rule is in docs/architecture.md, section "The math" (Communication).

Bytes are the bytes of the message that travelled (`modfl.core.codec.payload_bytes`: numel x element size of every
tensor in it, a codec's values, scales, indices and key headers included); GB are 10^9 bytes. The ledger is the single
source of the communication cost that summaries, budgets and plots report.
"""

from __future__ import annotations

import csv
import io
from collections import defaultdict
from dataclasses import dataclass, astuple
from typing import Iterable, Mapping

import torch

from modfl.core.codec import module_of_name, tensor_bytes

FIELDS = ("round", "phase_index", "phase", "direction", "module", "client", "bytes")


@dataclass(frozen=True)
class LedgerRow:
    round: int
    phase_index: int
    phase: str
    direction: str     # "down" or "up"
    module: str
    client: int
    bytes: int


class CommLedger:
    def __init__(self, key_module: Mapping[str, str]):
        self.key_module = dict(key_module)
        self.rows: list[LedgerRow] = []

    def copy(self) -> "CommLedger":
        """An independent ledger with the same rows (rows are frozen, so sharing them is safe)."""
        out = CommLedger(self.key_module)
        out.rows = list(self.rows)
        return out

    def record(self, round_: int, phase_index: int, phase: str, direction: str, client: int,
               tensors: Mapping[str, torch.Tensor]) -> int:
        per_module: dict[str, int] = defaultdict(int)
        for name, t in tensors.items():
            per_module[module_of_name(name, self.key_module)] += tensor_bytes(t.shape, t.dtype)
        for mod, b in per_module.items():
            self.rows.append(LedgerRow(round_, phase_index, phase, direction, mod, client, int(b)))
        return int(sum(per_module.values()))

    def total(self, direction: str | None = None, round_: int | None = None) -> int:
        return int(sum(r.bytes for r in self.rows
                       if (direction is None or r.direction == direction) and (round_ is None or r.round == round_)))

    def by(self, *fields: str) -> dict[tuple, int]:
        out: dict[tuple, int] = defaultdict(int)
        for r in self.rows:
            out[tuple(getattr(r, f) for f in fields)] += r.bytes
        return dict(out)

    def truncate_after(self, round_: int) -> None:
        """Drop rows of rounds > round_ (used on resume)."""
        self.rows = [r for r in self.rows if r.round <= round_]

    def to_csv(self) -> str:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(FIELDS)
        for r in self.rows:
            w.writerow(astuple(r))
        return buf.getvalue()

    @classmethod
    def from_csv(cls, text: str, key_module: Mapping[str, str]) -> "CommLedger":
        led = cls(key_module)
        rd = csv.reader(io.StringIO(text))
        header = next(rd, None)
        if header is None or tuple(header) != FIELDS:
            raise ValueError("ledger.csv has an unexpected header")
        for row in rd:
            led.rows.append(LedgerRow(int(row[0]), int(row[1]), row[2], row[3], row[4], int(row[5]), int(row[6])))
        return led

    @staticmethod
    def gb(nbytes: int) -> float:
        return nbytes / 1e9
