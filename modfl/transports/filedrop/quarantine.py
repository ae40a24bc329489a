"""Quarantine: invalid files are moved aside with a reason, never deleted and never fatal (docs/filedrop.md).

    DROP/quarantine/<flattened path>[.<n>]              the file, moved (renamed) out of the place it was found
    DROP/quarantine/<flattened path>[.<n>].reason.json  {"file": original relative path, "reason": ..., "time": ..., "size": ...}

The flattened name joins the original relative path with `__` (`clients__c1__outbox__r0003-p1.update.safetensors`), so
the status table can say whose file it was; a number is appended instead of ever overwriting an earlier one. The
reason record is written first and the file moved second: a kill in between leaves a record whose file is missing
(listed as such), never a quarantined file without its reason, and re-running the step on the still-present file
quarantines it again under the next free name.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

from modfl.transports.filedrop.atomic import atomic_write, fsync_dir, is_temp_name
from modfl.transports.filedrop.layout import DropLayout

REASON_SUFFIX = ".reason.json"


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
            try:
                rec = json.loads((qdir / name).read_text(encoding="utf-8"))
                if not isinstance(rec, dict):
                    raise ValueError
            except (OSError, ValueError):
                rec = {"reason": "(reason record unreadable)"}
            out.append(QuarantineEntry(name=fname, file=str(rec.get("file", fname)), reason=str(rec.get("reason", "")),
                                       time=str(rec.get("time", "")),
                                       size=rec.get("size") if isinstance(rec.get("size"), int) else None,
                                       present=fname in names))
        elif name + REASON_SUFFIX not in names:
            # placed here by hand or by an attacker: list it, say there is no record
            out.append(QuarantineEntry(name=name, file=name, reason="(no reason record)", time="", size=None,
                                       present=True))
    return sorted(out, key=lambda e: (e.time, e.name))
