"""Atomic, durable file writes for the drop and the state directories (docs/filedrop.md, "File names").

A file appears under its final name only complete: it is written under a temporary name in the same directory
(`.<name>.<random>.tmp`, a name every reader skips), fsynced, renamed into place and the directory fsynced, so a kill or
a power cut at any moment leaves the old file, the new file or a stray temporary file — never half of one under the
final name. It is `modfl.core.atomic`'s write (and shares its directory sync) plus what a drop needs: an explicit
file mode (private keys are 0600 from the first byte), refusing to replace an existing file, and the test kill points.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path

from modfl.core.atomic import fsync_dir  # noqa: F401 - one directory sync for every writer (re-exported)
from modfl.transports.filedrop.faults import kill_point

TEMP_PREFIX = "."
TEMP_SUFFIX = ".tmp"


def is_temp_name(name: str) -> bool:
    """True for names readers must skip: our temporaries and any hidden file (sync tools' partial files are hidden too,
    e.g. rsync's `.name.XXXXXX` and Syncthing's `.syncthing.name.tmp`)."""
    return name.startswith(TEMP_PREFIX) or name.endswith(TEMP_SUFFIX)


def temp_path_for(path: Path) -> Path:
    path = Path(path)
    return path.with_name(f"{TEMP_PREFIX}{path.name}.{secrets.token_hex(6)}{TEMP_SUFFIX}")


def atomic_write(path: Path, data: bytes | bytearray | memoryview, *, mode: int = 0o644,
                 overwrite: bool = True) -> None:
    """Write `data` to `path` atomically and durably. With `overwrite=False` an existing file is never replaced
    (FileExistsError), which is how enrolment refuses to clobber a key."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path_for(path)
    # O_EXCL: the temporary name is ours alone; the mode is set at creation so a private key is never world-readable.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), mode)
    try:
        try:
            os.fchmod(fd, mode)          # the umask may have narrowed a public file's mode; make it what was asked
        except OSError:
            pass
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        kill_point(f"write:{path}")
        if overwrite:
            os.replace(tmp, path)
        else:
            # link() fails with EEXIST instead of replacing: an atomic "create if absent" for a complete file.
            try:
                os.link(tmp, path)
            except FileExistsError:
                raise
            except OSError:
                # file systems without hard links (FAT): check, then rename (the window is ours, not an attacker's:
                # state directories are private)
                if path.exists():
                    raise FileExistsError(str(path))
                os.replace(tmp, path)
            else:
                os.unlink(tmp)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    fsync_dir(path.parent)
    kill_point(f"wrote:{path}")
