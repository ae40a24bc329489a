"""When a phase closes without every participant: the deadline-and-quorum rule every remote transport shares.

A phase closes when every participant answered, or once `deadline_s` seconds have passed since its work went out and
at least `quorum` (default 1) answered; the loop then aggregates over those who answered, weights renormalised
(`Transport.absent()`). The closure is recorded (`closures/rNNNN-pK.json`: participants and absentees), so a replay of
that phase after a restart closes it the same way, with the same participants, whoever answers this time; and a reply
that comes after its phase closed (a *late* one) is never read, so nothing is counted twice. The file drop
(`transports/filedrop/server.py`) and Flower (`engines/flower/server.py`) both close phases through this module
(docs/filedrop.md, docs/flower.md).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from modfl.core.atomic import atomic_write_bytes
from modfl.core.params import Param
from modfl.errors import UserError

# the phase-closing options (declared once: the file drop's transports, `modfl drop serve`'s flags and Flower's)
CLOSING_PARAMS = (
    Param("deadline_s", float, 0.0, "close a phase this many seconds after its work was published, if a quorum "
          "answered (0: wait for everyone)", min=0.0),
    Param("quorum", int, 0, "updates needed to close a phase at its deadline (0: 1)", min=0),
)


@dataclass(frozen=True)
class Closing:
    """`deadline_s` None: wait for everyone. `quorum` None: 1."""
    deadline_s: float | None = None
    quorum: int | None = None

    @classmethod
    def of(cls, deadline_s: float = 0.0, quorum: int = 0) -> "Closing":
        """From the options' values (0 means "not set")."""
        return cls(deadline_s or None, quorum or None)

    def check_reachable(self, participants: int, where: str) -> None:
        """A quorum larger than the phase's participants (a sampled cohort of --clients-per-round) could never be met,
        so the phase would wait for everyone after all: refused in one line before its work goes out."""
        if self.deadline_s is not None and (self.quorum or 1) > participants:
            raise UserError(f"{where}: quorum {self.quorum} exceeds the phase's {participants} participants "
                            f"(--clients-per-round?); give a quorum of at most {participants}")

    def due(self, waited_s: float, arrived: int) -> bool:
        """Whether a phase whose work went out `waited_s` ago, with `arrived` answers in, closes without the rest."""
        return self.deadline_s is not None and waited_s >= self.deadline_s and arrived >= (self.quorum or 1)


class Closures:
    """The recorded closures of one run, `folder/rNNNN-pK.json`; `name(c)`: how a client is written there; `write`:
    the atomic writer (the drop's has its fault-injection points)."""

    def __init__(self, folder: Path, name: Callable[[int], object] = int,
                 write: Callable[[Path, bytes], None] = atomic_write_bytes):
        self.folder, self.name, self.write = Path(folder), name, write

    def path(self, r: int, p: int) -> Path:
        return self.folder / f"r{r:04d}-p{p}.json"

    def participants(self, r: int, p: int, wanted: Sequence[int]) -> tuple[list[int], tuple[int, ...]] | None:
        """A phase closed before: (its participants among `wanted`, the absentees); None if it never closed early."""
        path = self.path(r, p)
        if not path.exists():
            return None
        got = set(json.loads(path.read_text())["participants"])
        return [c for c in wanted if self.name(c) in got], tuple(c for c in wanted if self.name(c) not in got)

    def record(self, r: int, p: int, participants: Sequence[int], absent: Sequence[int], **extra) -> Path:
        path = self.path(r, p)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.write(path, json.dumps({"round": r, "phase": p, "participants": [self.name(c) for c in participants],
                                     "absent": [self.name(c) for c in absent], **extra}).encode())
        return path
