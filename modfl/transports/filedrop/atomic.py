"""Atomic, durable file writes for the drop and the state directories (docs/filedrop.md, "File names").

A file appears under its final name only complete: it is written under a temporary name in the same directory
(`.<name>.<random>.tmp`, a name every reader skips), fsynced, renamed into place and the directory fsynced, so a kill or
a power cut at any moment leaves the old file, the new file or a stray temporary file — never half of one under the
final name. It is `modfl.core.atomic`'s write (one implementation of temp file, fsync, rename and directory sync) with
what a drop asks of it: the drop's temporary names, an explicit file mode (private keys are 0600 from the first byte),
refusing to replace an existing file, and the test kill and failure points.
"""

from __future__ import annotations

import secrets
from pathlib import Path

from modfl.core.atomic import atomic_write_bytes, fsync_dir  # noqa: F401 - fsync_dir re-exported: one for every writer
from modfl.transports.filedrop.faults import fail_point, kill_point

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
    fail_point(f"write:{path}")            # tests: a full disk or a read-only folder, before anything is written
    # the mode is set at creation so a private key is never world-readable; the kill point marks a complete file
    # still under its temporary name
    atomic_write_bytes(path, data, mode=mode, overwrite=overwrite, temp_path=temp_path_for,
                       before_commit=lambda: kill_point(f"write:{path}"))
    kill_point(f"wrote:{path}")
