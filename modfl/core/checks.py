"""Checks of the machine-facing inputs (output paths, devices) made before any work starts, so a run or an evaluation
that would fail at its end (a report that cannot be written, a device that does not exist) fails in its first second
with one line instead."""

from __future__ import annotations

import os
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


def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists() and p.parent != p:
        p = p.parent
    return p


def check_writable_dir(path: str | Path, flag: str) -> None:
    """`path` is, or can become, a directory this process can create files in."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{flag} {path}: exists and is not a directory")
    base = _nearest_existing(path)
    if not base.is_dir():
        raise ConfigError(f"{flag} {path}: {base} is a file, so no directory can be made there")
    if not os.access(base, os.W_OK | os.X_OK):
        raise ConfigError(f"{flag} {path}: {base} is not writable (permission denied)")


def check_output_file(path: str | Path, flag: str) -> None:
    """`path` can be written as a file (its directory exists or can be made; it is not a directory)."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{flag} {path}: is a directory; give a file name")
    base = _nearest_existing(path.parent)
    if not base.is_dir():
        raise ConfigError(f"{flag} {path}: {base} is a file, so nothing can be written under it")
    check_writable_dir(path.parent, flag)
    if path.exists() and not os.access(path, os.W_OK):
        raise ConfigError(f"{flag} {path}: is not writable (permission denied)")
