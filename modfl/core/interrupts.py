"""SIGTERM handled like Ctrl-C, and interrupts held back while a checkpoint is written (docs/architecture.md,
"Determinism and resume").

systemd, `docker stop` and job schedulers stop a process with SIGTERM, whose default action kills it on the spot, with
no word on how to resume. `signals_as_interrupts` (installed by `modfl.cli.main`) turns SIGTERM into `Terminated`, a
KeyboardInterrupt, so it takes the Ctrl-C path: one line, the resume hint, exit 143 (128 + 15) instead of 130.

A checkpoint is several files committed by `latest.json` (round files, ledger, then the marker, then old rounds
removed). Each file is atomic (`modfl.core.atomic`) and a kill anywhere leaves the previous checkpoint usable, but an
interrupt that is ours to time need not land in the middle: inside `uninterrupted()` a SIGINT or SIGTERM is recorded
and raised when the block ends, so the checkpoint being written is finished first (a few hundred milliseconds at most
on the built-in models). A second signal while held does not cut the write short either; SIGKILL still can, which the
atomic writes are for.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from typing import Iterator

_depth = 0                      # nesting depth of uninterrupted() blocks (main thread only: handlers run there)
_held: int | None = None        # the signal received inside a block, raised when the outermost block ends
_received: int | None = None    # the signal that interrupted the process, for the exit status and the message


class Terminated(KeyboardInterrupt):
    """The process got SIGTERM; a KeyboardInterrupt, so every Ctrl-C cleanup path runs for it too."""


def _interrupt(signum: int) -> KeyboardInterrupt:
    return Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()


def _handler(signum: int, frame) -> None:
    global _held, _received
    _received = signum
    if _depth:
        _held = signum
        return
    raise _interrupt(signum)


def received() -> int | None:
    """SIGINT or SIGTERM if one of them interrupted this process (under `signals_as_interrupts`), else None.

    Click turns a KeyboardInterrupt into its own Abort, which loses the exception's type; this does not."""
    return _received


@contextmanager
def signals_as_interrupts() -> Iterator[None]:
    """SIGINT and SIGTERM raise KeyboardInterrupt / Terminated (held inside `uninterrupted`); the previous handlers
    come back afterwards. Outside the main thread (where Python cannot install handlers) it does nothing."""
    global _received
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _received = None
    old = {s: signal.signal(s, _handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextmanager
def uninterrupted() -> Iterator[None]:
    """Hold SIGINT/SIGTERM until the block is done, then raise the held interrupt (a checkpoint is written whole)."""
    global _depth, _held
    _depth += 1
    try:
        yield
    except BaseException:
        # the block's own error (a full disk, say) is what the user must read; the held signal goes with it
        _depth -= 1
        if not _depth:
            _held = None
        raise
    _depth -= 1
    if not _depth and _held is not None:
        signum, _held = _held, None
        raise _interrupt(signum)
