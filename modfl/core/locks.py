"""An exclusive lock on a directory a process writes (a run directory; a drop server's home).

Two writers of one run directory interleave their records (two `modfl train --resume D` at once appended every line
after the kill twice), so the one that starts second gets one line naming the holder's pid and writes nothing. The lock
is `flock` on a file in the directory (`run.lock`, which holds the holder's pid): the kernel releases it when the
holder exits, however it exits (kill -9 included), so a stale lock never needs removing by hand. Within one process a
new lock of the same directory takes over from the old one (a run rebuilt in-process after an error).
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from modfl.errors import UserError

LOCK_FILE = "run.lock"
_HELD: dict[str, int] = {}      # resolved directory -> fd of its lock file, for this process


def lock_dir(directory: Path, what: str) -> None:
    """Hold `directory`'s lock for the rest of this process (or until `unlock_dir`); refuse if another process does.
    `what` names the directory in the message ("run directory", "drop server home")."""
    key = str(Path(directory).resolve())
    if key in _HELD:
        return
    path = Path(directory) / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
        os.close(fd)
        raise UserError(f"{directory}: this {what} is in use by process {holder} (another modfl run on it); wait for "
                        "it to finish or stop it, then run again") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode("ascii"), 0)
    _HELD[key] = fd


def unlock_dir(directory: Path) -> None:
    fd = _HELD.pop(str(Path(directory).resolve()), None)
    if fd is not None:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
