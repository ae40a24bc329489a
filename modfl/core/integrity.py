"""The record that binds one run's files together (docs/architecture.md, "Determinism and resume").

Per-file digests catch a damaged file; they do not catch a file that is intact but not this run's (another seed's
checkpoints copied over a run) or a value edited by hand (a ledger's byte count). So every checkpoint's `latest.json`
also records, under `integrity`: the run's id (drawn when its first checkpoint is written, and stored in every
checkpoint file's metadata), the tensor digests of the round's global and client files, and digests of the ledger and
of the metrics lines as of that round; and a `seal` over all of latest.json's fields. Resume recomputes each and
refuses, naming the file, whatever does not match.
"""

from __future__ import annotations

import hashlib
import json
import uuid
from pathlib import Path
from typing import Any, Mapping, Sequence

from modfl.errors import UserError

SEAL = "seal"


def text_digest(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def metrics_digest(lines: Sequence[Mapping[str, Any]]) -> str:
    """The digest of metrics lines as metrics.jsonl holds them (one `json.dumps` per line, which parses back exactly)."""
    return text_digest("".join(json.dumps(ln) + "\n" for ln in lines))


def new_run_id() -> str:
    return uuid.uuid4().hex


def seal(info: dict) -> dict:
    """`info` with a digest over all its other fields (canonical JSON)."""
    body = {k: v for k, v in info.items() if k != SEAL}
    return {**body, SEAL: text_digest(json.dumps(body, sort_keys=True))}


def check_seal(info: Mapping[str, Any], path: Path) -> None:
    """Refuse a latest.json whose fields were edited after it was written (files written before seals existed have
    none and are accepted)."""
    want = info.get(SEAL)
    if want is None:
        return
    if seal(dict(info))[SEAL] != want:
        raise UserError(f"{path}: its fields do not match its seal (the file was edited); restore it or start a new "
                        "run")


def check(what: str, have: str, want: str | None, path: Path, how: str) -> None:
    """One recorded digest against the file's: `how` says what a mismatch means."""
    if want is not None and have != want:
        raise UserError(f"{path}: {how} ({what} digest {have[:12]}, the checkpoint recorded {want[:12]}); restore it "
                        "or start a new run")
