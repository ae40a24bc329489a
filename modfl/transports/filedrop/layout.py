"""The drop folder's layout and path helpers (docs/filedrop.md, "Directory layout").

    DROP/
      config.safetensors                      the run's configuration and client order, signed by the server
      rounds/r0003/p1/work.safetensors        server: what phase 1 of round 3 trains (+ the tensors to download)
      rounds/r0003/p1/broadcast.safetensors   server: the model tensors sent after the phase closed
      clients/<cid>/inbox/r0003-p1.work.safetensors     server -> one client (per-client work, e.g. its own model)
      rounds/r0003/evaluate.safetensors       server: asks every client for its own model after round 3 (iso)
      clients/<cid>/outbox/r0003-p1.update.safetensors  client -> server: the client's update for that phase
      clients/<cid>/outbox/r0003.model.safetensors      client -> server: its own model, answering evaluate
      quarantine/<name>  +  <name>.reason.json          invalid files moved aside, with why

Every path is built from validated parts (ids from `names.py`, non-negative ints), so no name from a file or a user
ever reaches the file system unchecked; `inside()` additionally resolves symbolic links and refuses anything that
ends up outside the drop. Temporary names (`.name.<random>.tmp`) are skipped by every listing.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from modfl.errors import UserError
from modfl.transports.filedrop.atomic import is_temp_name
from modfl.transports.filedrop.names import check_client_id

SUFFIX = ".safetensors"


def _nonneg(v: object, what: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < 0 or v > 999_999:
        raise ValueError(f"{what} must be an int in 0..999999, got {v!r}")
    return v


def round_dir_name(rnd: int) -> str:
    return f"r{_nonneg(rnd, 'round'):04d}"


def phase_tag(rnd: int, phase: int) -> str:
    return f"r{_nonneg(rnd, 'round'):04d}-p{_nonneg(phase, 'phase')}"


@dataclass(frozen=True)
class DropLayout:
    root: Path

    def __post_init__(self):
        object.__setattr__(self, "root", Path(self.root))

    # -- fixed places ----------------------------------------------------------------------------------------------------
    @property
    def rounds_dir(self) -> Path:
        return self.root / "rounds"

    @property
    def clients_dir(self) -> Path:
        return self.root / "clients"

    @property
    def quarantine_dir(self) -> Path:
        return self.root / "quarantine"

    # -- server files -------------------------------------------------------------------------------------------------------
    def phase_dir(self, rnd: int, phase: int) -> Path:
        return self.rounds_dir / round_dir_name(rnd) / f"p{_nonneg(phase, 'phase')}"

    def work_path(self, rnd: int, phase: int) -> Path:
        return self.phase_dir(rnd, phase) / f"work{SUFFIX}"

    def broadcast_path(self, rnd: int, phase: int) -> Path:
        return self.phase_dir(rnd, phase) / f"broadcast{SUFFIX}"

    def evaluate_path(self, rnd: int) -> Path:
        """The server's request for every client's own model after round `rnd` (strategies that evaluate clients)."""
        return self.rounds_dir / round_dir_name(rnd) / f"evaluate{SUFFIX}"

    # -- per-client files ------------------------------------------------------------------------------------------------
    def client_dir(self, client: str) -> Path:
        return self.clients_dir / check_client_id(client)

    def inbox(self, client: str) -> Path:
        return self.client_dir(client) / "inbox"

    def outbox(self, client: str) -> Path:
        return self.client_dir(client) / "outbox"

    def client_work_path(self, client: str, rnd: int, phase: int) -> Path:
        return self.inbox(client) / f"{phase_tag(rnd, phase)}.work{SUFFIX}"

    def update_path(self, client: str, rnd: int, phase: int) -> Path:
        return self.outbox(client) / f"{phase_tag(rnd, phase)}.update{SUFFIX}"

    def model_path(self, client: str, rnd: int) -> Path:
        """The client's own model after round `rnd`, answering `evaluate_path(rnd)`."""
        return self.outbox(client) / f"{round_dir_name(rnd)}.model{SUFFIX}"

    # -- set-up and listings ---------------------------------------------------------------------------------------------
    def create(self, clients: tuple[str, ...] | list[str] = ()) -> None:
        for d in (self.rounds_dir, self.clients_dir, self.quarantine_dir):
            d.mkdir(parents=True, exist_ok=True)
        for c in clients:
            self.inbox(c).mkdir(parents=True, exist_ok=True)
            self.outbox(c).mkdir(parents=True, exist_ok=True)

    def listed_clients(self) -> list[str]:
        """Client folders present in the drop with a safe name (others are ignored: only enrolment makes a client)."""
        if not self.clients_dir.is_dir():
            return []
        return sorted(e.name for e in os.scandir(self.clients_dir)
                      if e.is_dir(follow_symlinks=False) and _safe_client_name(e.name))

    def inside(self, path: Path) -> Path:
        """`path` if it lies inside the drop once symbolic links are resolved, else a one-line UserError."""
        return inside(self.root, path)


def _safe_client_name(name: str) -> bool:
    try:
        check_client_id(name)
    except UserError:
        return False
    return True


def inside(root: Path, path: Path) -> Path:
    """Refuse a path that escapes `root`: absolute paths elsewhere, `..` components, or symbolic links (anywhere on the
    way) that point outside. Returns `path` unchanged when it is safe."""
    root, path = Path(root), Path(path)
    if not path.is_absolute():
        if ".." in path.parts:
            raise UserError(f"refusing path {str(path)[:200]!r}: '..' is not allowed in drop paths")
        path = root / path
    if ".." in path.parts:
        raise UserError(f"refusing path {str(path)[:200]!r}: '..' is not allowed in drop paths")
    real_root = os.path.realpath(root)
    real = os.path.realpath(path)
    if os.path.commonpath([real_root, real]) != real_root:
        raise UserError(f"refusing path {str(path)[:200]!r}: it resolves outside the drop {str(root)!r} "
                        f"(symbolic link or absolute path)")
    return path


def resolve(root: Path, relative: str) -> Path:
    """A relative path named inside a file (e.g. a quarantine record) -> a checked path in the drop."""
    if not isinstance(relative, str) or not relative or os.path.isabs(relative) or "\\" in relative:
        raise UserError(f"refusing path {str(relative)[:200]!r}: drop paths are relative, '/'-separated")
    return inside(root, Path(relative))


def scan(directory: Path) -> Iterator[Path]:
    """Regular files in `directory` in name order, skipping temporary names, sub-folders and symbolic links (a link in
    the drop is never followed; a caller that wants to quarantine links can list them with `scan_links`)."""
    try:
        entries = sorted(os.scandir(directory), key=lambda e: e.name)
    except FileNotFoundError:
        return
    for e in entries:
        if is_temp_name(e.name) or e.is_symlink():
            continue
        if e.is_file(follow_symlinks=False):
            yield Path(e.path)


def scan_links(directory: Path) -> list[Path]:
    try:
        return sorted(Path(e.path) for e in os.scandir(directory) if e.is_symlink())
    except FileNotFoundError:
        return []
