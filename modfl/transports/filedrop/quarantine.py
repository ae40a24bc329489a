"""Quarantine: invalid files are moved aside with a reason, never fatal (docs/filedrop.md).

    DROP/quarantine/<flattened path>[.<n>]              the file, moved (renamed) out of the place it was found
    DROP/quarantine/<flattened path>[.<n>].reason.json  {"file": original relative path, "reason": ..., "time": ..., "size": ...}

The flattened name joins the original relative path with `__` (`clients__c1__outbox__r0003-p1.update.safetensors`), so
the status table can say whose file it was; a number is appended instead of ever overwriting an earlier one. The
reason record is written first and the file moved second: a kill in between leaves a record whose file is missing
(listed as such), never a quarantined file without its reason, and re-running the step on the still-present file
quarantines it again under the next free name.

The quarantine is bounded (`QuarantineLimits`: a number of files and a number of bytes): once over either, its oldest
entries are removed until it is within both (`trim_quarantine`). The server also remembers what it quarantined
(`QuarantineBook`, `state/quarantine.json` in its own state directory, never in the drop): the same bytes turning up
again at the same place (a robot re-publishing its kept copy of a refused update) are left where they are and not
quarantined again, so a loop between a robot and the server cannot fill the drop.
"""

from __future__ import annotations

import json
import os
import stat
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import blake3

from modfl.transports.filedrop.atomic import atomic_write, fsync_dir, is_temp_name
from modfl.transports.filedrop.layout import DropLayout

REASON_SUFFIX = ".reason.json"
_MAX_RECORD_BYTES = 64 << 10      # a reason record is a few hundred bytes; anything larger was not written by modfl


@dataclass(frozen=True)
class QuarantineLimits:
    """How much the quarantine may hold; over either limit its oldest entries are removed first."""
    max_files: int = 1000
    max_bytes: int = 1_000_000_000


@dataclass(frozen=True)
class QuarantineEntry:
    name: str               # file name inside quarantine/
    file: str               # where it was found, relative to the drop
    reason: str
    time: str
    size: int | None
    present: bool           # False when the record exists but the file does not (killed mid-quarantine)


def _flat(layout: DropLayout, path: Path) -> str:
    try:
        rel = Path(os.path.abspath(path)).relative_to(os.path.abspath(layout.root))
    except ValueError:
        raise ValueError(f"{path} is not inside the drop {layout.root}") from None
    return "__".join(rel.parts).lstrip(".") or "file"


def _move_no_replace(src: Path, dst: Path) -> None:
    try:
        # fails with EEXIST rather than replacing; a symbolic link is moved as the link, never as what it points to
        os.link(src, dst, follow_symlinks=False)
    except (FileExistsError, FileNotFoundError):
        raise
    except OSError:
        # no hard links (FAT, some sync mounts): check then rename
        if os.path.lexists(dst):
            raise FileExistsError(str(dst)) from None
        os.rename(src, dst)
        return
    os.unlink(src)


def quarantine(layout: DropLayout | Path, path: Path, reason: str) -> Path | None:
    """Move `path` (inside the drop) into quarantine with `reason`. Returns the quarantined path, or None when the file
    had already vanished (deleted, or quarantined by an earlier run): quarantining is idempotent."""
    layout = layout if isinstance(layout, DropLayout) else DropLayout(layout)
    path = Path(path)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    qdir = layout.quarantine_dir
    qdir.mkdir(parents=True, exist_ok=True)
    base = _flat(layout, path)
    reason = " ".join(str(reason).split())[:2000]      # one line, bounded
    rel = str(Path(os.path.abspath(path)).relative_to(os.path.abspath(layout.root)))
    for n in range(10_000):
        name = base if n == 0 else f"{base}.{n}"
        dst, rec = qdir / name, qdir / (name + REASON_SUFFIX)
        if os.path.lexists(dst) or os.path.lexists(rec):
            continue
        record = {"file": rel, "reason": reason, "size": st.st_size,
                  "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        try:
            atomic_write(rec, (json.dumps(record, sort_keys=True) + "\n").encode(), overwrite=False)
        except FileExistsError:
            continue
        try:
            _move_no_replace(path, dst)
        except FileNotFoundError:        # vanished meanwhile: nothing to keep
            os.unlink(rec)
            return None
        except FileExistsError:
            os.unlink(rec)
            continue
        fsync_dir(qdir)
        fsync_dir(path.parent)
        return dst
    raise RuntimeError(f"quarantine: no free name for {base} after 10000 tries")


def list_quarantine(layout: DropLayout | Path) -> list[QuarantineEntry]:
    """Every quarantined file (and orphaned record), oldest first: for `modfl drop status`."""
    layout = layout if isinstance(layout, DropLayout) else DropLayout(layout)
    qdir = layout.quarantine_dir
    try:
        names = {e.name for e in os.scandir(qdir) if not is_temp_name(e.name)}
    except FileNotFoundError:
        return []
    out = []
    for name in sorted(names):
        if name.endswith(REASON_SUFFIX):
            fname = name[:-len(REASON_SUFFIX)]
            rec = _read_record(qdir / name)
            out.append(QuarantineEntry(name=fname, file=str(rec.get("file", fname)), reason=str(rec.get("reason", "")),
                                       time=str(rec.get("time", "")),
                                       size=rec.get("size") if isinstance(rec.get("size"), int) else None,
                                       present=fname in names))
        elif name + REASON_SUFFIX not in names:
            # placed here by hand or by an attacker: list it, say there is no record
            out.append(QuarantineEntry(name=name, file=name, reason="(no reason record)", time="", size=None,
                                       present=True))
    return sorted(out, key=lambda e: (e.time, e.name))


def _read_record(path: Path) -> dict:
    """A reason record, or a stand-in when it is unreadable. The quarantine is in the drop, so a record may be anyone's:
    it is read only up to a few kB and only when its JSON is flat enough to parse without recursing."""
    from modfl.transports.filedrop.message import nesting_within
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                raise ValueError
            raw = os.read(fd, _MAX_RECORD_BYTES + 1)
        finally:
            os.close(fd)
        if len(raw) > _MAX_RECORD_BYTES or nesting_within(raw, 4) is not True:
            raise ValueError
        rec = json.loads(raw.decode("utf-8"))
        if not isinstance(rec, dict):
            raise ValueError
        return rec
    except (OSError, ValueError):
        return {"reason": "(reason record unreadable)"}


def _entry_order(qdir: Path, e: QuarantineEntry) -> tuple:
    """Oldest first: the record's time, then its modification time (the time field has whole seconds), then the name;
    a file put there by hand, without a record, by its own modification time."""
    try:
        mtime = os.lstat(qdir / (e.name + REASON_SUFFIX) if e.time else qdir / e.name).st_mtime_ns
    except OSError:
        mtime = 0
    stamp = e.time or time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(mtime / 1e9))
    return (stamp, mtime, e.name)


def trim_quarantine(layout: DropLayout | Path, limits: QuarantineLimits) -> list[tuple[QuarantineEntry, int]]:
    """Remove the oldest quarantine entries (file and record) until at most `limits.max_files` entries holding at most
    `limits.max_bytes` remain; returns what was removed, with the bytes each freed, oldest first. The file goes before
    its record, so a kill in between leaves a record listed as missing, which the next trim removes."""
    layout = layout if isinstance(layout, DropLayout) else DropLayout(layout)
    qdir = layout.quarantine_dir
    entries = sorted(list_quarantine(layout), key=lambda e: _entry_order(qdir, e))
    sizes = []
    for e in entries:
        try:
            sizes.append(os.lstat(qdir / e.name).st_size if e.present else 0)
        except OSError:
            sizes.append(0)
    count, total, removed = len(entries), sum(sizes), []
    for e, size in zip(entries, sizes):
        if count <= limits.max_files and total <= limits.max_bytes:
            break
        for f in (qdir / e.name, qdir / (e.name + REASON_SUFFIX)):
            try:
                os.unlink(f)
            except FileNotFoundError:
                pass
        count, total = count - 1, total - size
        removed.append((e, size))
    if removed:
        fsync_dir(qdir)
    return removed


_FULL_HASH_BYTES = 256 << 20      # files up to this size are hashed whole; a larger one by its size, head and tail


def content_key(path: Path) -> str:
    """What identifies a file's bytes for "the same bytes again": BLAKE3 of the whole file (of its size, first and last
    MiB beyond 256 MiB: a drop message's first MiB holds its signed payload digest), or what it is when it is not a
    regular file. Opened like a message (no links followed, a FIFO does not block)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    except OSError as e:
        return f"unopenable:{e.errno}"       # a symbolic link (O_NOFOLLOW), a file without read permission
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            return f"special:{stat.S_IFMT(st.st_mode)}"
        h = blake3.blake3(str(st.st_size).encode() + b"\n", max_threads=1)
        if st.st_size <= _FULL_HASH_BYTES:
            while chunk := os.read(fd, 1 << 20):
                h.update(chunk)
        else:
            h.update(os.pread(fd, 1 << 20, 0))
            h.update(os.pread(fd, 1 << 20, st.st_size - (1 << 20)))
        return h.hexdigest()
    finally:
        os.close(fd)


BOOK_FILE = "quarantine.json"
_REMEMBERED = 4096                # the newest quarantined (place, bytes) pairs the server remembers


class QuarantineBook:
    """What a server quarantined, kept in its own state directory (`state/quarantine.json`; trusted, never in the drop):
    for each quarantined file the place it was found and a key of its bytes (`content_key`), the quarantine's limits,
    and what was removed to stay within them.

    Whether bytes are refused depends only on the bytes and the place (a phase's update is checked against that phase's
    work, a name against the phase in progress), so the same bytes at the same place are refused again: `known()` says
    so without verifying them, and the server leaves them where they are. A robot that re-publishes its copy of a
    refused update then finds exactly it in its outbox and stops re-publishing; a different file at that place is
    verified as usual. A file is hashed only where something was quarantined from its place, and once (its identity,
    device, inode, size and modification time, is cached), not at every poll."""

    def __init__(self, state_dir: Path, layout: DropLayout | None, limits: QuarantineLimits | None = None,
                 log: Callable[[str], None] | None = None):
        self.path = Path(state_dir) / BOOK_FILE
        self.layout, self.log = layout, log or (lambda msg: None)
        self.doc = self._load()
        stored = self.doc.get("limits") if isinstance(self.doc.get("limits"), dict) else {}
        self.limits = limits or QuarantineLimits(**{k: int(v) for k, v in stored.items()
                                                    if k in ("max_files", "max_bytes") and isinstance(v, int)})
        self._keys: dict[tuple, str] = {}
        self._told: set[tuple] = set()
        if limits is not None and stored != {"max_files": limits.max_files, "max_bytes": limits.max_bytes}:
            self._save()            # limits given now apply to later starts and to status, too

    def _load(self) -> dict:
        try:
            doc = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            doc = {}            # none yet, or damaged: it is a memory only, and starts again empty
        if not isinstance(doc, dict) or not isinstance(doc.get("seen"), list):
            doc = {"seen": []}
        doc.setdefault("removed", {"files": 0, "bytes": 0, "last": ""})
        doc.setdefault("repeats", 0)
        return doc

    def _save(self) -> None:
        self.doc["limits"] = {"max_files": self.limits.max_files, "max_bytes": self.limits.max_bytes}
        self.doc["seen"] = self.doc["seen"][-_REMEMBERED:]
        atomic_write(self.path, (json.dumps(self.doc, sort_keys=True) + "\n").encode(), mode=0o600)

    def _rel(self, path: Path) -> str:
        return Path(os.path.abspath(path)).relative_to(os.path.abspath(self.layout.root)).as_posix()

    def key(self, path: Path) -> tuple[str, tuple] | None:
        """(content key, identity) of the file at `path`, hashed once per identity; None when it is not there."""
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            return None
        ident = (os.path.abspath(path), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)
        if ident not in self._keys:
            self._keys[ident] = content_key(path)
        return self._keys[ident], ident

    def known(self, path: Path, note: bool = True) -> dict | None:
        """The remembered entry when `path` holds bytes already quarantined from that place, else None. `note`: count
        and log the repeat (the server; `modfl drop status` only looks)."""
        rel = self._rel(path)
        here = [e for e in self.doc["seen"] if isinstance(e, dict) and e.get("file") == rel]
        got = self.key(path) if here else None
        if got is None:
            return None
        entry = next((e for e in reversed(here) if e.get("key") == got[0]), None)
        if entry is not None and note and got[1] not in self._told:
            # said once per file that turns up, not at every poll
            self._told.add(got[1])
            self.doc["repeats"] = int(self.doc.get("repeats", 0)) + 1
            self._save()
            self.log(f"{rel}: the same bytes as quarantine/{entry.get('name')} ({entry.get('reason', '')[:120]}); "
                     "left in place, not quarantined again")
        return entry

    def put(self, path: Path, reason: str, key: str | None = None, say: str | None = None) -> Path | None:
        """Quarantine `path` (see `quarantine`), remember its bytes (`key`: of what was verified, when the caller has
        it), log `say`, and trim the quarantine to its limits; the quarantined path, or None when the file had
        vanished (nothing logged)."""
        rel = self._rel(path)
        key = key if key is not None else (self.key(path) or ("", ()))[0]
        dst = quarantine(self.layout, path, reason)
        if dst is None:
            return None
        if say:
            self.log(say)
        self.doc["seen"].append({"file": rel, "key": key, "name": dst.name, "reason": " ".join(reason.split())[:300]})
        removed = trim_quarantine(self.layout, self.limits)
        if removed:
            rec = self.doc["removed"]
            rec.update(files=int(rec.get("files", 0)) + len(removed),
                       bytes=int(rec.get("bytes", 0)) + sum(n for _, n in removed),
                       last=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
            self.log(f"quarantine over its limits ({self.describe_limits()}): removed the {len(removed)} oldest "
                     f"({', '.join(e.name for e, _ in removed[:3])}{', ...' if len(removed) > 3 else ''})")
        self._save()
        return dst

    def describe_limits(self) -> str:
        return f"{self.limits.max_files} files, {self.limits.max_bytes / 1e6:g} MB"

    def status_line(self, entries: list[QuarantineEntry]) -> str:
        """One line for `modfl drop status`: what the quarantine holds, its limits, what was removed and ignored."""
        held = sum(e.size or 0 for e in entries if e.present)
        line = ((f"quarantine: {len(entries)} file(s), {held / 1e6:.1f} MB" if entries else "quarantine: empty")
                + f"; limits {self.describe_limits()} (modfl drop serve --quarantine-files / --quarantine-mb)")
        rec = self.doc["removed"]
        if rec.get("files"):
            line += (f"; {rec['files']} oldest removed to stay within them ({int(rec.get('bytes', 0)) / 1e6:.1f} MB, "
                     f"last {rec.get('last', '?')})")
        if self.doc.get("repeats"):
            line += f"; {self.doc['repeats']} repeat(s) of quarantined bytes left in place, not quarantined again"
        return line
