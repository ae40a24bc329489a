"""Derived seeds: every random stream is a pure function of (run seed, purpose, round, phase, client).

That is what makes a resumed run bitwise-identical to an uninterrupted one: nothing depends on how much randomness was
consumed before the checkpoint.
"""

from __future__ import annotations

import random

import numpy as np
import torch


def derive_seed(*parts: int | str) -> int:
    ints = [p if isinstance(p, int) else int.from_bytes(str(p).encode()[:8].ljust(8, b"\0"), "little") for p in parts]
    return int(np.random.SeedSequence([abs(i) for i in ints]).generate_state(1, dtype=np.uint64)[0] >> 1)


def seed_everything(seed: int) -> torch.Generator:
    """Seed torch, numpy and random globally (for code that uses the global RNGs) and return a torch Generator."""
    torch.manual_seed(seed)
    np.random.seed(seed % (2**32))
    random.seed(seed)
    g = torch.Generator()
    g.manual_seed(seed)
    return g
