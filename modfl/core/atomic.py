"""Atomic, durable file writes: the one helper every modfl writer uses (run directories, synthetic roots, reports).

A write goes to a sibling temporary file, which is fsynced, renamed over the target and the directory fsynced, so a
kill or a power cut at any moment leaves either the old file or the new one, never half of one, and a file that a
later commit marker (a run's `latest.json`, a synthetic root's manifest) vouches for is on disk before the marker is.
One rule for every file: a cheaper "rename only" variant for bulk data would make the marker's promise depend on the
file system's ordering of data and metadata.

The file gets the mode an ordinary `open(path, "w")` would give (0o666 less the umask), not `mkstemp`'s 0o600, so a
run directory or data root written by one user stays readable by the group the umask allows.
"""

from __future__ import annotations

import os
from pathlib import Path

_FLAGS = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)


def _open_temp(path: Path) -> tuple[int, Path]:
    # O_EXCL with a random name instead of tempfile.mkstemp: mkstemp forces mode 0o600, whereas os.open with 0o666
    # lets the kernel apply the umask, as for any other new file
    for _ in range(100):
        tmp = path.with_name(f".{path.name}.{os.urandom(4).hex()}.tmp")
        try:
            return os.open(tmp, _FLAGS, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"{path.parent}: could not create a temporary file for {path.name}")


def fsync_dir(directory: Path) -> None:
    """Make a rename in `directory` durable (a no-op where the platform or file system cannot sync a directory)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # platforms without directory handles (Windows) have nothing to sync
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems refuse fsync on a directory; the rename itself already happened
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    """Write `data` to `path` atomically and durably (temp file, fsync, rename, fsync of the directory)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _open_temp(path)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    fsync_dir(path.parent)


def atomic_write_text(path: Path | str, text: str) -> None:
    """`atomic_write_bytes` of `text` in UTF-8."""
    atomic_write_bytes(path, text.encode("utf-8"))
