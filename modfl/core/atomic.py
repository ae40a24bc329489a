"""Atomic, durable file writes: the one helper every modfl writer uses (run directories, synthetic roots, reports).

A write goes to a sibling temporary file, which is fsynced, renamed over the target and the directory fsynced, so a
kill or a power cut at any moment leaves either the old file or the new one, never half of one, and a file that a
later commit marker (a run's `latest.json`, a synthetic root's manifest) vouches for is on disk before the marker is.
One rule for every file: a cheaper "rename only" variant for bulk data would make the marker's promise depend on the
file system's ordering of data and metadata.

The file gets the mode an ordinary `open(path, "w")` would give (0o666 less the umask), not `mkstemp`'s 0o600, so a
run directory or data root written by one user stays readable by the group the umask allows. The file drop's writer
(`transports/filedrop/atomic.py`) is this one with its own temporary names, an explicit mode, "create if absent" and
its crash-test kill points.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

# O_NOFOLLOW changes nothing next to O_EXCL (which already refuses any existing name, a link included); it is kept so
# the flags say what the drop's writer relies on
_FLAGS = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0) | getattr(os, "O_NOFOLLOW", 0)


def _default_temp(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.urandom(4).hex()}.tmp")


def _open_temp(path: Path, mode: int | None, temp_path: Callable[[Path], Path]) -> tuple[int, Path]:
    # O_EXCL with a random name instead of tempfile.mkstemp: mkstemp forces mode 0o600, whereas os.open with 0o666
    # lets the kernel apply the umask, as for any other new file; an explicit mode is set at creation (a private key
    # is never readable by others, not even for a moment)
    for _ in range(100):
        tmp = temp_path(path)
        try:
            fd = os.open(tmp, _FLAGS, 0o666 if mode is None else mode)
        except FileExistsError:
            continue
        if mode is not None:
            try:
                os.fchmod(fd, mode)  # the umask may have narrowed the mode; make it what was asked
            except OSError:
                pass
        return fd, tmp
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


def _commit(tmp: Path, path: Path, overwrite: bool) -> None:
    if overwrite:
        os.replace(tmp, path)
        return
    # link() fails with EEXIST instead of replacing: an atomic "create if absent" for a complete file
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise
    except OSError:
        # file systems without hard links (FAT): check, then rename (the window is the writer's own where the folder
        # is private)
        if path.exists():
            raise FileExistsError(str(path))
        os.replace(tmp, path)
    else:
        os.unlink(tmp)


def atomic_write_bytes(path: Path | str, data: bytes | bytearray | memoryview, *, mode: int | None = None,
                       overwrite: bool = True, temp_path: Callable[[Path], Path] | None = None,
                       before_commit: Callable[[], None] | None = None) -> None:
    """Write `data` to `path` atomically and durably (temp file, fsync, rename, fsync of the directory).

    `mode` None: 0o666 less the umask (an ordinary new file); an int: exactly that mode. `overwrite=False` never
    replaces an existing file (FileExistsError). `temp_path(path)` names the temporary file (default
    `.<name>.<random>.tmp` beside it); `before_commit()` runs once the data is synced, before the rename.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _open_temp(path, mode, temp_path or _default_temp)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if before_commit is not None:
            before_commit()
        _commit(tmp, path, overwrite)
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
