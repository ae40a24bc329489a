"""Drop messages: one signed safetensors file each (docs/filedrop.md, "Messages" and "Security model").

A message is a standard safetensors file (readable by any safetensors tool) whose header metadata carries

    modfl_drop  format version ("2")          kind       work | broadcast | update | ...
    federation  federation id                 round      decimal          phase  decimal phase index
    phase_name  the strategy's phase name     sender     "server" or a client id
    base        the digest this message binds to (the model or work message it answers)
    payload     "blake3:" + BLAKE3 over the tensors' canonical encoding (see `tensors_digest`)
    body        canonical JSON object with the kind's own fields
    signature   Ed25519, hex, over the canonical JSON of all other fields

Writers produce exactly one byte sequence per content (sorted JSON, fixed tensor order, fixed padding) and the reader
accepts only that sequence: any changed byte either fails a check or changes signed content, so a file that verifies is
bit-for-bit the file its sender wrote. Untrusted files are parsed here, by hand, with every check done before the work
it guards (the header length before reading the header, sizes before reading data, the signature before hashing the
payload); `safetensors.torch.load_file` is never called on them, and nothing is ever unpickled.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import stat
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import blake3
import torch
from json.encoder import encode_basestring_ascii as _enc_str

# re-exported: the drop's client and server, and tests, take them from here
from modfl.core.screening import SQ_NORM_LIMIT, non_finite, too_large_to_average  # noqa: F401
from modfl.core.screening import all_finite as _all_finite
from modfl.errors import UserError
from modfl.transports.filedrop import keys as _keys
from modfl.transports.filedrop.atomic import atomic_write, is_temp_name
from modfl.transports.filedrop.names import check_federation_id, check_sender

# Version 2: the payload digest is BLAKE3 (version 1 used SHA-256). A file of another version is refused with a reason
# that names both, before any other check can give a vaguer one (docs/filedrop.md, "Messages").
FORMAT_VERSION = "2"
_FORMAT_NOTES = {"1": "SHA-256 payload digests, modfl before the BLAKE3 switch", "2": "BLAKE3 payload digests"}
PAYLOAD_ALGORITHM = "blake3"
_SIGN_DOMAIN = b"modfl-drop-message-v1\n"      # domain separation: a drop signature means nothing anywhere else
_PAYLOAD_DOMAIN = b"modfl-drop-payload-v1\n"
_DIGEST_DOMAIN = b"modfl-drop-digest-v1\n"

SIGNED_FIELDS = ("base", "body", "federation", "kind", "modfl_drop", "payload", "phase", "phase_name", "round", "sender")
METADATA_FIELDS = frozenset(SIGNED_FIELDS) | {"signature"}
EXPECT_REQUIRED = ("federation", "kind", "sender", "round", "phase", "base")

DTYPES: dict[str, torch.dtype] = {
    "F64": torch.float64, "F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16,
    "I64": torch.int64, "I32": torch.int32, "I16": torch.int16, "I8": torch.int8, "U8": torch.uint8,
    "BOOL": torch.bool,
}
_DTYPE_NAME = {v: k for k, v in DTYPES.items()}
_ITEMSIZE = {k: torch.empty((), dtype=v).element_size() for k, v in DTYPES.items()}
_FLOATING = {"F64", "F32", "F16", "BF16"}
_MAX_RANK = 16
# A safetensors header nests three levels: the header object, a tensor entry (or the metadata map), a shape or offsets
# list. A body is a small JSON object; 32 levels leave room for a configuration's tables and stay far below Python's
# recursion limit, which json.loads reaches near 1,000 levels (RecursionError: not a reason, a crash).
MAX_HEADER_DEPTH = 3
MAX_BODY_DEPTH = 32
_NOT_BRACKETS = bytes(b for b in range(256) if b not in b"[]{}")
_ONE_KIND = bytes.maketrans(b"{}", b"[]")
# in a skeleton (`_skeleton`): the metadata key and a flat map of strings to strings after it
_METADATA_KEY = re.compile(rb'"M"\s*:\s*')
_FLAT_MAP = re.compile(rb'\{\s*(?:""\s*:\s*""\s*(?:,\s*""\s*:\s*""\s*)*)?\}')


class Incomplete(UserError):
    """The file is not complete yet (still being synced or written): try again later; never quarantine for this alone."""


class Rejected(UserError):
    """The file is invalid, forged, stale or not what was expected; `reason` is one line for the quarantine record."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class Limits:
    """Size limits checked before anything is read or allocated. Defaults suit models up to ~1 GB; a caller that knows
    the model sets `max_file_bytes` to its update size plus header slack."""
    max_header_bytes: int = 8 << 20
    max_file_bytes: int = 1 << 30
    max_tensors: int = 100_000


DEFAULT_LIMITS = Limits()


@dataclass
class Message:
    kind: str
    federation: str
    round: int
    phase: int
    phase_name: str
    sender: str
    base: str
    payload: str
    body: dict
    tensors: dict[str, torch.Tensor]
    digest: str                     # identifies this message (what a reply puts in its `base`)
    path: Path | None = None
    nbytes: int = 0
    metadata: dict[str, str] = field(default_factory=dict, repr=False)


# -- canonical encodings -------------------------------------------------------------------------------------------------
def _cjson(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def _signed_bytes(meta: Mapping[str, str]) -> bytes:
    return _SIGN_DOMAIN + _cjson({k: meta[k] for k in SIGNED_FIELDS}).encode("ascii")


def _digest_of_meta(meta: Mapping[str, str]) -> str:
    return hashlib.sha256(_DIGEST_DOMAIN + _signed_bytes(meta) + b"\n" + meta["signature"].encode("ascii")).hexdigest()


def _check_little_endian() -> None:
    if sys.byteorder != "little":
        # safetensors is little-endian on disk and the payload digest hashes raw bytes; a big-endian host would need a
        # byte swap on every tensor, which nothing here does.
        raise UserError("the file-drop transport needs a little-endian host")


def _raw(t: torch.Tensor) -> memoryview:
    """The tensor's bytes in memory (little-endian, C order), without a copy when it is already contiguous on CPU."""
    t = t.detach()
    if t.device.type != "cpu":
        t = t.cpu()
    t = t.contiguous().reshape(-1)
    return memoryview(t.view(torch.uint8).numpy()) if t.numel() else memoryview(b"")


def _digest_entries(entries) -> str:
    """entries: iterable of (name, dtype_name, shape, bytes-like) in any order."""
    # BLAKE3, one thread: ~3x faster than SHA-256 over a 12.8 MB update here (docs/BENCHMARKS.md, "File drop"), with
    # the same 256-bit strength; max_threads=1 so hashing never takes cores beyond the run's thread budget
    # (docs/architecture.md, "Threads") and costs the same whatever the machine has free.
    h = blake3.blake3(_PAYLOAD_DOMAIN, max_threads=1)
    for name, dt, shape, data in sorted(entries, key=lambda e: e[0]):
        # == _cjson([name, dt, list(shape)]), spelled out: json.dumps per tensor costs more than hashing small ones
        desc = f'[{_enc_str(name)},"{dt}",[{",".join(map(str, shape))}]]'.encode("ascii")
        h.update(len(desc).to_bytes(8, "little"))
        h.update(desc)
        h.update(len(data).to_bytes(8, "little"))
        h.update(data)
    return f"{PAYLOAD_ALGORITHM}:{h.hexdigest()}"


def _dtype_name(t: torch.Tensor, name: str) -> str:
    try:
        return _DTYPE_NAME[t.dtype]
    except KeyError:
        raise UserError(f"tensor {name!r} has dtype {t.dtype}, which drop messages do not carry "
                        f"(allowed: {', '.join(sorted(DTYPES))})") from None


def tensors_digest(tensors: Mapping[str, torch.Tensor]) -> str:
    """"blake3:" + BLAKE3 over the canonical encoding of a state dict: for each tensor in name order, its name, dtype and shape
    (length-prefixed JSON) and its raw little-endian bytes (length-prefixed). Independent of file layout, so the server's
    model digest, a message's `payload` and a client's view of the same tensors agree."""
    _check_little_endian()
    return _digest_entries((n, _dtype_name(t, n), tuple(t.shape), _raw(t)) for n, t in tensors.items())


def _layout(entries: Mapping[str, tuple[str, tuple[int, ...]]]) -> tuple[list[str], dict[str, tuple[int, int]]]:
    """Data order and offsets: larger elements first, then by dtype, then by name. Every tensor starts aligned to its
    element size (the header is padded to 8 bytes) and can be viewed in place, and each dtype's tensors form one run of
    bytes that the finiteness check reduces in one call."""
    order = sorted(entries, key=lambda n: (-_ITEMSIZE[entries[n][0]], entries[n][0], n))
    offsets, pos = {}, 0
    for n in order:
        dt, shape = entries[n]
        size = math.prod(shape) * _ITEMSIZE[dt]
        offsets[n] = (pos, pos + size)
        pos += size
    return order, offsets


def _header_bytes(entries: Mapping[str, tuple[str, tuple[int, ...]]], meta: Mapping[str, str]) -> tuple[bytes, list[str], dict]:
    order, offsets = _layout(entries)
    header: dict[str, Any] = {"__metadata__": dict(meta)}
    for n in order:
        dt, shape = entries[n]
        header[n] = {"dtype": dt, "shape": list(shape), "data_offsets": list(offsets[n])}
    raw = _cjson(header).encode("ascii")
    raw += b" " * (-(8 + len(raw)) % 8)
    return raw, order, offsets


# -- writing -------------------------------------------------------------------------------------------------------------
def _check_fields(kind: str, fields: Mapping[str, Any]) -> dict[str, str]:
    unknown = set(fields) - {"federation", "round", "phase", "phase_name", "sender", "base", "body"}
    if unknown:
        raise ValueError(f"unknown message fields {sorted(unknown)}")
    for k in ("federation", "round", "phase", "sender", "base"):
        if k not in fields:
            raise ValueError(f"message field {k!r} is required")
    if not isinstance(kind, str) or not kind.isidentifier() or not kind.islower():
        raise ValueError(f"message kind must be a lower-case identifier, got {kind!r}")
    for k in ("round", "phase"):
        v = fields[k]
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ValueError(f"message field {k!r} must be a non-negative int, got {v!r}")
    body = fields.get("body", {})
    if not isinstance(body, Mapping):
        raise ValueError("message body must be a JSON object (dict)")
    base, phase_name = fields["base"], fields.get("phase_name", "")
    if not isinstance(base, str) or not isinstance(phase_name, str):
        raise ValueError("message fields 'base' and 'phase_name' must be strings")
    return {
        "modfl_drop": FORMAT_VERSION, "kind": kind,
        "federation": check_federation_id(fields["federation"]),
        "round": str(fields["round"]), "phase": str(fields["phase"]), "phase_name": phase_name,
        "sender": check_sender(fields["sender"]), "base": base, "body": _cjson(dict(body)),
    }


def pack(kind: str, tensors: Mapping[str, torch.Tensor], fields: Mapping[str, Any],
         signing_key: _keys.Ed25519PrivateKey) -> bytes:
    """Serialise and sign one message. `fields`: federation, round, phase, sender, base (required), phase_name, body.
    The same inputs give the same bytes (Ed25519 signatures are deterministic)."""
    _check_little_endian()
    meta = _check_fields(kind, fields)
    raws, entries = {}, {}
    for n, t in tensors.items():
        if not isinstance(n, str) or not n or n == "__metadata__":
            raise ValueError(f"invalid tensor name {n!r}")
        entries[n] = (_dtype_name(t, n), tuple(int(s) for s in t.shape))
        raws[n] = _raw(t)
    meta["payload"] = _digest_entries((n, *entries[n], raws[n]) for n in entries)
    meta["signature"] = _keys.sign(signing_key, _signed_bytes(meta))
    header, order, _ = _header_bytes(entries, meta)
    # one copy of the tensor bytes, straight into the result
    return b"".join([len(header).to_bytes(8, "little"), header, *(raws[n] for n in order)])


def publish(path: Path, data: bytes) -> None:
    """Put a packed message at `path` atomically: readers see nothing, or the whole file under its final name."""
    path = Path(path)
    if is_temp_name(path.name):
        raise ValueError(f"{path.name!r} is a temporary name that readers skip; publish under a final name")
    atomic_write(path, data, mode=0o644)


def digest(data: bytes) -> str:
    """The digest of a packed message (what `open_message` reports as `Message.digest`), from its header alone."""
    n = int.from_bytes(data[:8], "little")
    meta = json.loads(data[8:8 + n])["__metadata__"]
    return _digest_of_meta(meta)


# -- reading -------------------------------------------------------------------------------------------------------------
def _no_duplicates(pairs):
    d = {}
    for k, v in pairs:
        if k in d:
            raise ValueError(f"duplicate key {k!r}")
        d[k] = v
    return d


def _reject_constant(c):
    raise ValueError(f"non-JSON constant {c}")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _skeleton(text: bytes) -> bytes | None:
    """The JSON text `text` with every string replaced by `""` (and the string `__metadata__` by `"M"`), or None when
    a string is not terminated. Escaped backslashes and quotes are cut first, so every quote left delimits a string;
    all of it splits and joins at C speed, without a regular expression that could backtrack."""
    parts = text.replace(b"\\\\", b"").replace(b'\\"', b"").split(b'"')
    if len(parts) % 2 == 0:
        return None
    pieces = parts[:]
    pieces[1::2] = [b'"M"' if s == b"__metadata__" else b'""' for s in parts[1::2]]
    return b"".join(pieces)


def _depth_within(skeleton: bytes, depth: int) -> bool | None:
    """Whether the brackets of a skeleton nest at most `depth` deep (True), deeper (False) or do not pair up (None)."""
    brackets = skeleton.translate(None, _NOT_BRACKETS)
    if brackets.count(b"[") != brackets.count(b"]") or brackets.count(b"{") != brackets.count(b"}"):
        return None
    # one kind of bracket from here (json.loads refuses `[}` later): bytes.replace removes the pairs present before
    # the pass, not those a removal brings together, so each pass peels exactly one level of a balanced text
    brackets = brackets.translate(_ONE_KIND)
    for _ in range(depth):
        if not brackets:
            return True
        brackets = brackets.replace(b"[]", b"")
    return True if not brackets else (False if b"[]" in brackets else None)


def nesting_within(text: bytes, depth: int) -> bool | None:
    """Whether the JSON text `text` nests at most `depth` levels deep (True), deeper (False), or is not JSON at all
    (None: a string not terminated, brackets that do not pair up), found without parsing or recursing: strings cut out,
    everything but brackets dropped, and each of `depth` passes removes the innermost pairs, so balanced text of depth
    d is gone after d passes."""
    skeleton = _skeleton(text)
    return None if skeleton is None else _depth_within(skeleton, depth)


def _precheck_header(raw: bytes) -> None:
    """The checks a header passes before it is parsed at all (so nothing recurses, and nothing is built for a header
    that is not a safetensors one): ASCII, brackets nested at most `MAX_HEADER_DEPTH` deep, and the metadata, where
    there is one, a flat map of strings to strings (what safetensors metadata is)."""
    if raw[:1] != b"{":
        raise Rejected("header is not a JSON object (not a safetensors file)")
    if not raw.isascii():
        raise Rejected("header is not ASCII (a safetensors header written by modfl is)")
    skeleton = _skeleton(raw)
    if skeleton is None:
        raise Rejected("header is not valid JSON (a string is not terminated)")
    nesting = _depth_within(skeleton, MAX_HEADER_DEPTH)
    if nesting is False:
        raise Rejected(f"header nests deeper than {MAX_HEADER_DEPTH} levels (a safetensors header has "
                       f"{MAX_HEADER_DEPTH}); refused before parsing it")
    if nesting is None:
        raise Rejected("header is not valid JSON (its brackets do not pair up)")
    if not all(_FLAT_MAP.match(skeleton, m.end()) for m in _METADATA_KEY.finditer(skeleton)):
        raise Rejected("header metadata is not a flat map of strings to strings (safetensors metadata is); "
                       "not a modfl drop message")


def _load_header(raw: bytes) -> tuple[dict, dict[str, str]]:
    """(tensor entries, metadata) of a header that passed `_precheck_header`; the version and metadata fields checked."""
    _precheck_header(raw)
    try:
        header = json.loads(raw.decode("ascii"), object_pairs_hook=_no_duplicates, parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError) as e:
        raise Rejected(f"header is not valid JSON ({str(e)[:120]})") from None
    if not isinstance(header, dict):
        raise Rejected("header is not a JSON object")
    meta = header.pop("__metadata__", None)
    if not isinstance(meta, dict) or not all(isinstance(v, str) for v in meta.values()):
        raise Rejected("header has no string metadata: not a modfl drop message")
    # the version first: a file of another version may differ in its fields too, and the version is the clear reason
    version = meta.get("modfl_drop")
    if version is not None and version != FORMAT_VERSION:
        note = _FORMAT_NOTES.get(version, "unknown to this modfl")
        raise Rejected(f"drop format version {version[:16]!r} ({note}); this modfl reads version {FORMAT_VERSION!r} "
                       f"({_FORMAT_NOTES[FORMAT_VERSION]}): the sender must run the same modfl")
    if set(meta) != METADATA_FIELDS:
        missing, extra = sorted(METADATA_FIELDS - set(meta)), sorted(set(meta) - METADATA_FIELDS)
        raise Rejected(f"metadata fields wrong (missing {missing}, unexpected {extra}): not a modfl drop message")
    alg = meta["payload"].partition(":")[0] if ":" in meta["payload"] else ""
    if alg != PAYLOAD_ALGORITHM:
        raise Rejected(f"payload digest algorithm {alg[:16]!r} is not supported (this modfl verifies "
                       f"{PAYLOAD_ALGORITHM})")
    return header, meta


def _check_entry(n: str, e, limits: Limits) -> tuple[tuple[str, tuple[int, ...]], tuple[int, int]]:
    """((dtype, shape), (begin, end)) of one tensor entry of a header, checked."""
    if not isinstance(e, dict) or set(e) != {"dtype", "shape", "data_offsets"}:
        raise Rejected(f"tensor {n[:80]!r}: malformed header entry")
    dt, shape, off = e["dtype"], e["shape"], e["data_offsets"]
    if dt not in DTYPES:
        raise Rejected(f"tensor {n[:80]!r}: dtype {str(dt)[:16]!r} is not allowed")
    if (not isinstance(shape, list) or len(shape) > _MAX_RANK
            or not all(_is_int(s) and 0 <= s < 2 ** 62 for s in shape)):
        raise Rejected(f"tensor {n[:80]!r}: malformed shape")
    if not isinstance(off, list) or len(off) != 2 or not all(_is_int(o) and 0 <= o <= limits.max_file_bytes for o in off):
        raise Rejected(f"tensor {n[:80]!r}: data offsets malformed or beyond the size limit")
    nbytes = math.prod(shape) * _ITEMSIZE[dt]
    if off[1] - off[0] != nbytes:
        raise Rejected(f"tensor {n[:80]!r}: data offsets span {off[1] - off[0]} bytes, shape and dtype need {nbytes}")
    return (dt, tuple(shape)), (off[0], off[1])


def _parse_header(raw: bytes, limits: Limits) -> tuple[dict[str, str], dict[str, tuple[str, tuple[int, ...]]], dict]:
    header, meta = _load_header(raw)
    if len(header) > limits.max_tensors:
        raise Rejected(f"{len(header)} tensors, more than the limit of {limits.max_tensors}")
    entries, offsets = {}, {}
    for n, e in header.items():
        entries[n], offsets[n] = _check_entry(n, e, limits)
    pos = 0
    for n in sorted(offsets, key=lambda k: offsets[k]):
        if offsets[n][0] != pos:
            raise Rejected(f"tensor {n[:80]!r}: data offsets overlap or leave a gap")
        pos = offsets[n][1]
    canonical, _, _ = _header_bytes(entries, meta)
    if canonical != raw:
        raise Rejected("header is not in canonical form (not written by modfl, or altered)")
    return meta, entries, offsets


_PICKLE_REASON = "a zip/pickle file (torch.save format?); drop files are safetensors and nothing is ever unpickled"


def _looks_pickled(head: bytes) -> bool:
    # Only used to word the reason of a file already rejected: a valid header length may start with these bytes too.
    return head[:4] == b"PK\x03\x04" or head[:1] == b"\x80"


def _read_exact(fd: int, n: int, buf: bytearray | memoryview | None = None) -> bytearray | memoryview:
    buf = bytearray(n) if buf is None else buf
    view, got = memoryview(buf), 0
    while got < n:
        k = os.readv(fd, [view[got:]])
        if k == 0:
            break
        got += k
    if got < n:
        raise Incomplete(f"file is shorter than its header declares ({got} of {n} bytes read); still being synced?")
    return buf


def _open_checked(path: Path, limits: Limits):
    """Open and read the header; returns (fd, size, meta, entries, offsets, data_start). Caller closes fd."""
    if is_temp_name(path.name):
        raise Incomplete(f"{path.name}: temporary name, not published yet")
    try:
        # O_NONBLOCK: a FIFO planted under a message name must not hang the server in open(); O_NOFOLLOW: no links
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    except FileNotFoundError:
        raise Incomplete(f"{path.name}: not there (yet)") from None
    except OSError as e:
        if os.path.islink(path):
            raise Rejected(f"{path.name}: is a symbolic link; drop files must be regular files") from None
        raise Rejected(f"{path.name}: cannot be opened ({e.strerror})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise Rejected(f"{path.name}: not a regular file")
        size = st.st_size
        if size == 0:
            raise Incomplete(f"{path.name}: empty (still being synced?)")
        if size > limits.max_file_bytes:
            raise Rejected(f"{path.name}: {size} bytes, more than the limit of {limits.max_file_bytes}")
        if size < 8:
            raise Incomplete(f"{path.name}: {size} bytes, shorter than the 8-byte header length")
        head = bytes(_read_exact(fd, 8))
        n = int.from_bytes(head, "little")
        if n > limits.max_header_bytes:
            # a torch.save zip ("PK\3\4...") or a raw pickle reads as an absurd header length and ends here, unread
            raise Rejected(f"{path.name}: " + (_PICKLE_REASON if _looks_pickled(head) else
                           f"header claims {n} bytes, more than the limit of {limits.max_header_bytes}"))
        if n < 2:
            raise Rejected(f"{path.name}: header length {n} is too small for a safetensors header")
        if size < 8 + n:
            raise Incomplete(f"{path.name}: {size} bytes, shorter than its {n}-byte header (still being synced?)")
        raw = bytes(_read_exact(fd, n))
        try:
            meta, entries, offsets = _parse_header(raw, limits)
        except Rejected as e:
            raise Rejected(f"{path.name}: " + (_PICKLE_REASON if _looks_pickled(head) else e.reason)) from None
        data_len = max((o[1] for o in offsets.values()), default=0)
        declared = 8 + n + data_len
        if size < declared:
            raise Incomplete(f"{path.name}: {size} of {declared} bytes (still being synced?)")
        if size > declared:
            raise Rejected(f"{path.name}: {size - declared} bytes after the declared end (appended data)")
        return fd, size, meta, entries, offsets, 8 + n
    except BaseException:
        os.close(fd)
        raise


def peek(path: Path, limits: Limits = DEFAULT_LIMITS) -> dict[str, str]:
    """The metadata of a well-formed message, NOT verified (no signature or payload check): for routing and status
    tables only. Raises Incomplete/Rejected like `open_message` for structural problems."""
    fd, *_rest = _open_checked(Path(path), limits)
    os.close(fd)
    return dict(_rest[1])


def _normalise_spec(spec: Mapping[str, Any]) -> dict[str, tuple[str, tuple[int, ...]]]:
    out = {}
    for n, v in spec.items():
        if isinstance(v, torch.Tensor):
            out[n] = (_dtype_name(v, n), tuple(v.shape))
            continue
        dt, shape = v
        out[n] = (_DTYPE_NAME[dt] if isinstance(dt, torch.dtype) else str(dt), tuple(int(s) for s in shape))
    return out


def spec_of(tensors: Mapping[str, torch.Tensor]) -> dict[str, tuple[str, tuple[int, ...]]]:
    """The expected-tensors spec for `open_message` from a template state dict (names, dtypes, shapes)."""
    return _normalise_spec(tensors)


def _check_expect(meta: Mapping[str, str], expect: Mapping[str, Any]) -> None:
    missing = [k for k in EXPECT_REQUIRED if k not in expect]
    if missing:
        # a programming error: every caller must state what it expects (None explicitly means "any")
        raise ValueError(f"open_message: expect must name {missing} (use None to accept any value)")
    for k, want in expect.items():
        if k not in METADATA_FIELDS or k in ("signature", "payload", "body", "modfl_drop"):
            raise ValueError(f"open_message: cannot expect field {k!r}")
        if want is None:
            continue
        if meta[k] != str(want):
            raise Rejected(f"{k} is {meta[k][:80]!r}, expected {str(want)[:80]!r}"
                           + (" (stale or replayed)" if k in ("round", "phase", "base") else ""))


def _dtype_runs(entries, offsets) -> dict[str, tuple[int, int]]:
    """(start, end) of each floating dtype's bytes; contiguous runs in canonical files (checked: the header is canonical)."""
    runs: dict[str, tuple[int, int]] = {}
    for n, (dt, _) in entries.items():
        b, e = offsets[n]
        if dt in _FLOATING and e > b:
            lo, hi = runs.get(dt, (b, e))
            runs[dt] = (min(lo, b), max(hi, e))
    return runs


def open_message(path: Path, verify_key: _keys.Ed25519PublicKey, expect: Mapping[str, Any],
                 limits: Limits = DEFAULT_LIMITS, spec: Mapping[str, Any] | None = None) -> Message:
    """Read and verify one message; the tensors view the file's bytes without a copy.

    expect: federation, kind, sender, round, phase, base (all required; None = any) and optionally phase_name.
    spec: optional {name: (dtype, shape)} (torch or safetensors dtype names, or a template tensor) the tensors must match
    exactly. Raises Incomplete (try later) or Rejected (quarantine it)."""
    path = Path(path)
    fd, size, meta, entries, offsets, start = _open_checked(path, limits)
    try:
        try:
            body = _verified_body(meta, verify_key, expect)
            if spec is not None:
                _check_spec(spec, entries)
            tensors = _read_tensors(fd, size - start, meta, entries, offsets)
        except Rejected as e:
            raise Rejected(e.reason if e.reason.startswith(path.name) else f"{path.name}: {e.reason}") from None
    finally:
        os.close(fd)
    return Message(kind=meta["kind"], federation=meta["federation"], round=int(meta["round"]), phase=int(meta["phase"]),
                   phase_name=meta["phase_name"], sender=meta["sender"], base=meta["base"], payload=meta["payload"],
                   body=body, tensors=tensors, digest=_digest_of_meta(meta), path=path, nbytes=size, metadata=dict(meta))


def _verified_body(meta: Mapping[str, str], verify_key: _keys.Ed25519PublicKey, expect: Mapping[str, Any]) -> dict:
    """The message's JSON body, once its signature and header are what `expect` asks (else Rejected)."""
    if not _keys.verify(verify_key, meta["signature"], _signed_bytes(meta)):
        raise Rejected(f"signature does not verify with the key of {str(expect.get('sender'))[:40]!r} "
                       f"(forged, altered, or signed by someone else)")
    _check_expect(meta, expect)
    for k in ("round", "phase"):
        if not (meta[k].isdigit() and meta[k].isascii()):
            raise Rejected(f"{k} {meta[k][:20]!r} is not a decimal number")
    return body_of(meta)


def body_of(meta: Mapping[str, str]) -> dict:
    """The JSON object in a message's `body` field (else Rejected): nesting checked before it is parsed, so a deep body
    (signed by an enrolled but malicious client, or unverified, as `modfl drop status` reads it) is a reason, not a
    RecursionError."""
    text = meta.get("body")
    if not isinstance(text, str) or not text.isascii():
        raise Rejected("body is not an ASCII JSON string")
    if nesting_within(text.encode("ascii"), MAX_BODY_DEPTH) is not True:
        raise Rejected(f"body is not valid JSON or nests deeper than {MAX_BODY_DEPTH} levels")
    try:
        body = json.loads(text, parse_constant=_reject_constant)
    except ValueError:
        raise Rejected("body is not valid JSON") from None
    if not isinstance(body, dict):
        raise Rejected("body is not a JSON object")
    return body


def _check_spec(spec: Mapping[str, Any], entries: Mapping[str, tuple]) -> None:
    want = _normalise_spec(spec)
    if set(want) != set(entries):
        missing, extra = sorted(set(want) - set(entries)), sorted(set(entries) - set(want))
        raise Rejected(f"tensor names differ from the expected ones (missing {missing[:5]}"
                       f"{'...' if len(missing) > 5 else ''}, unexpected {extra[:5]}"
                       f"{'...' if len(extra) > 5 else ''})")
    for n, (dt, shape) in want.items():
        if entries[n] != (dt, shape):
            raise Rejected(f"tensor {n!r} is {entries[n][0]}{list(entries[n][1])}, "
                           f"expected {dt}{list(shape)}")


def _read_tensors(fd: int, data_len: int, meta: Mapping[str, str], entries: Mapping[str, tuple],
                  offsets: Mapping[str, tuple[int, int]]) -> dict[str, torch.Tensor]:
    """The payload's tensors, read from `fd` into one buffer and viewed without a copy, once its digest matches the
    signed one and every value is finite (else Rejected)."""
    # torch.empty, not bytearray: no zero-fill, and memory the allocator hands back between messages is reused
    # instead of freshly mapped and faulted in page by page (a server reads one such buffer per update)
    buf = torch.empty(data_len, dtype=torch.uint8)
    view = memoryview(buf.numpy()) if data_len else memoryview(b"")
    if data_len:
        _read_exact(fd, data_len, view)
    if os.read(fd, 1):
        raise Rejected("file grew while being read (appended data)")
    got = _digest_entries((n, dt, shape, view[offsets[n][0]:offsets[n][1]])
                          for n, (dt, shape) in entries.items())
    if got != meta["payload"]:
        raise Rejected("payload digest mismatch: tensor data altered or corrupted")
    tensors = {}
    for n in sorted(entries):
        dt, shape = entries[n]
        b, e = offsets[n]
        count = (e - b) // _ITEMSIZE[dt]
        # views of the buffer (no copy); offsets are aligned to the element size (canonical layout)
        t = buf[b:e].view(DTYPES[dt]) if count else torch.empty(0, dtype=DTYPES[dt])
        tensors[n] = t.reshape(shape)
    for dt, (b, e) in _dtype_runs(entries, offsets).items():
        run = buf[b:e].view(DTYPES[dt])
        if not _all_finite(run):
            bad = next(n for n in sorted(entries) if entries[n][0] == dt and not _all_finite(tensors[n]))
            raise Rejected(f"tensor {bad!r} has non-finite values (NaN or Inf)")
    return tensors
