"""Checks of the machine-facing inputs (output paths, devices) made before any work starts, so a run or an evaluation
that would fail at its end (a report that cannot be written, a device that does not exist) fails in its first second
with one line instead."""

from __future__ import annotations

import errno
import os
import stat
import tempfile
from pathlib import Path

from modfl.errors import ConfigError


def check_device(device: str, flag: str = "--device") -> None:
    """A torch device that exists here (CUDA asked for on a machine without it is refused)."""
    import torch
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise ConfigError(f"{flag} {device!r} is not a torch device (try cpu or cuda)") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"{flag} {device}: CUDA is not available on this machine; use {flag} cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(f"{flag} {device}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    elif dev.type == "meta":      # holds no data: training or scoring on it cannot mean anything
        raise ConfigError(f"{flag} {device!r}: modfl runs on cpu or cuda devices")


def describe_path(path: str | Path) -> str:
    """What `path` is, as the end of a sentence about it: "is a file", "is a folder", "is a symlink loop",
    "is a broken symlink (to X)", "does not exist", ... — so a refusal names the actual problem, not a guess."""
    path = Path(path)
    try:
        st = os.stat(path)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            return "is a symlink loop"
        if exc.errno == errno.EACCES:
            return "cannot be reached (permission denied on a folder above it)"
        if exc.errno == errno.ENOTDIR:
            return f"does not exist ({_nearest_existing(path.parent)} is a file, not a folder)"
        if os.path.islink(path):
            return f"is a broken symlink (to {os.readlink(path)}, which does not exist)"
        return "does not exist" if exc.errno == errno.ENOENT else f"cannot be examined ({exc.strerror})"
    if stat.S_ISDIR(st.st_mode):
        return "is a folder"
    if stat.S_ISREG(st.st_mode):
        return "is a file"
    kinds = {stat.S_ISFIFO: "a named pipe", stat.S_ISSOCK: "a socket", stat.S_ISCHR: "a character device",
             stat.S_ISBLK: "a block device"}
    return "is " + next((name for test, name in kinds.items() if test(st.st_mode)), "not a regular file")


def _nearest_existing(path: Path) -> Path:
    # lexists: a symlink loop or a dangling link is where the path stops being creatable, not a missing step
    p = path
    while not os.path.lexists(p) and p.parent != p:
        p = p.parent
    return p


def _probe(base: Path, path: Path, flag: str) -> None:
    """Create and remove a file in `base`: permission bits do not tell root (or anyone) about a read-only mount or
    a virtual file system such as /proc, where every write fails."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".modfl-probe-", dir=base)
    except OSError as exc:
        hint = "; is it a read-only or virtual file system?" if exc.errno in (errno.EROFS, errno.ENOENT) else ""
        raise ConfigError(f"{flag} {path}: cannot create files in {base} ({exc.strerror}){hint}") from None
    os.close(fd)
    os.unlink(tmp)


def check_writable_dir(path: str | Path, flag: str, shown: str | Path | None = None) -> None:
    """`path` is, or can become, a directory this process can create files in (tried, not guessed from modes).
    Messages name `shown` (default `path`): the file to be written there, when checking a file's folder."""
    path = Path(path)
    shown = path if shown is None else shown
    if os.path.lexists(path) and not path.is_dir():
        where = "" if shown == path else f"{path} "
        raise ConfigError(f"{flag} {shown}: {where}exists and is not a directory (it {describe_path(path)})")
    base = _nearest_existing(path)
    if not base.is_dir():
        raise ConfigError(f"{flag} {shown}: {base} {describe_path(base)}, so no directory can be made there")
    if not os.access(base, os.W_OK | os.X_OK):
        raise ConfigError(f"{flag} {shown}: {base} is not writable (permission denied)")
    _probe(base, shown, flag)


def check_output_file(path: str | Path, flag: str) -> None:
    """`path` can be written as a file (its directory exists or can be made; it is not a directory, a device or a
    symlink loop)."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{flag} {path}: is a directory; give a file name")
    kind = describe_path(path) if os.path.lexists(path) else "does not exist"
    if kind != "is a file" and kind != "does not exist" and not kind.startswith("is a broken symlink"):
        raise ConfigError(f"{flag} {path}: {kind}; give a regular file name")
    base = _nearest_existing(path.parent)
    if not base.is_dir():
        raise ConfigError(f"{flag} {path}: {base} {describe_path(base)}, so it is not a directory and nothing can "
                          "be written under it")
    check_writable_dir(path.parent, flag, shown=path)
    if path.exists() and not os.access(path, os.W_OK):
        raise ConfigError(f"{flag} {path}: is not writable (permission denied)")


def not_a_folder(path: str | Path) -> str:
    """Why `path` is not a usable folder, for "PATH: ..." messages: "does not exist", "is a file, not a folder",
    "is a symlink loop, not a folder"."""
    kind = describe_path(path)
    return kind if kind.startswith("does not exist") or kind.startswith("cannot") else f"{kind}, not a folder"


def mem_available() -> int | None:
    """The bytes the kernel says can be allocated now (MemAvailable), None where /proc/meminfo cannot say."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None
