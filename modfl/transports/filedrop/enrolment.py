"""Enrolment: the server's identity and records, and the bundle handed to a robot (docs/filedrop.md, "Enrolment").

Server state directory (the server's own, never the drop):

    STATE/server.key          the server's Ed25519 private key, PEM, 0600
    STATE/enrolment.json      {"federation", "server_key", "clients": {cid: {"key": hex, "samples": N}}}

Client bundle (a directory handed to the robot out of band — USB stick, scp — and kept outside the drop):

    BUNDLE/client.key         the client's private key, PEM, 0600
    BUNDLE/bundle.json        {"federation", "client", "samples", "client_key", "server_key"}

The bundle is the root of trust on the robot: the server key in it is the only key the client accepts work from. The
enrolment record is the root of trust on the server: the only keys it accepts updates from, and each client's sample
count, which caps the weight an update may claim.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
from dataclasses import dataclass
from pathlib import Path

from modfl.errors import UserError
from modfl.transports.filedrop import keys as _keys
from modfl.transports.filedrop.atomic import atomic_write, fsync_dir, temp_path_for
from modfl.transports.filedrop.message import Rejected
from modfl.transports.filedrop.names import check_client_id, check_federation_id

SERVER_KEY = "server.key"
ENROLMENT = "enrolment.json"
CLIENT_KEY = "client.key"
BUNDLE = "bundle.json"
_VERSION = "1"


def new_federation_id() -> str:
    return "fed-" + secrets.token_hex(6)


def _check_samples(samples: object, what: str) -> int:
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise UserError(f"{what}: the sample count must be a positive integer, got {samples!r}")
    return samples


def _refuse_inside_drop(path: Path, drop: Path | None, what: str) -> None:
    if drop is None:
        return
    real_drop = os.path.realpath(drop)
    real = os.path.realpath(path)
    if os.path.commonpath([real_drop, real]) == real_drop:
        raise UserError(f"{what} {path} lies inside the drop {drop}; private keys must never enter the drop — "
                        f"choose a directory outside it")


def _read_json(path: Path, what: str, hint: str) -> dict:
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserError(f"{path}: {what} not found; {hint}") from None
    except (OSError, UnicodeDecodeError, ValueError):
        raise UserError(f"{path}: garbled {what} (not the JSON modfl writes); {hint}") from None
    if not isinstance(doc, dict):
        raise UserError(f"{path}: garbled {what} (not a JSON object); {hint}")
    return doc


# -- server side ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EnrolledClient:
    client: str
    key: _keys.Ed25519PublicKey
    samples: int


@dataclass
class ServerState:
    state_dir: Path
    federation: str
    key: _keys.Ed25519PrivateKey
    clients: dict[str, EnrolledClient]

    @property
    def public_key(self) -> _keys.Ed25519PublicKey:
        return self.key.public_key()

    def client_key(self, client: str) -> _keys.Ed25519PublicKey:
        """The enrolled key of `client`; Rejected for an unknown client (its files are quarantined)."""
        try:
            return self.clients[client].key
        except KeyError:
            raise Rejected(f"client {str(client)[:40]!r} is not enrolled in federation {self.federation}") from None

    def check_samples(self, client: str, claimed: object) -> int:
        """An update's claimed sample count must be a positive int no larger than the enrolled count."""
        cap = self.clients[client].samples if client in self.clients else None
        if cap is None:
            raise Rejected(f"client {str(client)[:40]!r} is not enrolled in federation {self.federation}")
        if isinstance(claimed, bool) or not isinstance(claimed, int) or claimed < 1:
            raise Rejected(f"client {client!r} claims a sample count of {str(claimed)[:20]!r}; a positive int is needed")
        if claimed > cap:
            raise Rejected(f"client {client!r} claims {claimed} samples, more than the {cap} it was enrolled with")
        return claimed


def _write_enrolment(st: ServerState) -> None:
    doc = {"modfl_drop_enrolment": _VERSION, "federation": st.federation, "server_key": _keys.public_hex(st.key),
           "clients": {c: {"key": _keys.public_hex(e.key), "samples": e.samples} for c, e in sorted(st.clients.items())}}
    atomic_write(st.state_dir / ENROLMENT, (json.dumps(doc, indent=2, sort_keys=True) + "\n").encode(), mode=0o600)


def init_server_state(state_dir: Path, federation: str | None = None, *, drop: Path | None = None) -> ServerState:
    """Create the server's key and an empty enrolment record. Refuses an existing state (it would orphan every robot)."""
    state_dir = Path(state_dir)
    _refuse_inside_drop(state_dir, drop, "the server state directory")
    if (state_dir / SERVER_KEY).exists() or (state_dir / ENROLMENT).exists():
        raise UserError(f"{state_dir}: already holds a server identity; use it (or move it away to start a new "
                        f"federation)")
    federation = check_federation_id(federation if federation is not None else new_federation_id())
    key = _keys.generate_key()
    state_dir.mkdir(parents=True, exist_ok=True)
    _keys.save_private_key(state_dir / SERVER_KEY, key)
    st = ServerState(state_dir, federation, key, {})
    _write_enrolment(st)
    return st


def load_server_state(state_dir: Path) -> ServerState:
    state_dir = Path(state_dir)
    hint = f"is {state_dir} the server state written by `modfl drop init`?"
    key = _keys.load_private_key(state_dir / SERVER_KEY)
    doc = _read_json(state_dir / ENROLMENT, "enrolment record", hint)
    where = state_dir / ENROLMENT
    try:
        federation = check_federation_id(doc["federation"])
        if doc["server_key"] != _keys.public_hex(key):
            raise UserError(f"{where}: records a server key that is not {state_dir / SERVER_KEY}'s; the state "
                            f"directory mixes two federations")
        clients = {}
        for c, rec in dict(doc["clients"]).items():
            check_client_id(c)
            clients[c] = EnrolledClient(c, _keys.public_from_hex(rec["key"], f"{where}: client {c}"),
                                        _check_samples(rec["samples"], f"{where}: client {c}"))
    except (KeyError, TypeError, AttributeError):
        raise UserError(f"{where}: garbled enrolment record (missing fields); {hint}") from None
    return ServerState(state_dir, federation, key, clients)


def enroll(state_dir: Path, client: str, samples: int, bundle_dir: Path, *, drop: Path | None = None,
           replace: bool = False) -> "Bundle":
    """Enrol `client` with a fresh key pair: record its public key and sample count in the server state, and write its
    bundle to `bundle_dir` (which must not exist, and must not be inside `drop`). `replace` re-keys an enrolled client
    (its old bundle stops working) — also the way out if a kill left a record without a bundle."""
    client = check_client_id(client)
    samples = _check_samples(samples, f"client {client}")
    bundle_dir = Path(bundle_dir)
    _refuse_inside_drop(bundle_dir, drop, "the bundle directory")
    if os.path.lexists(bundle_dir):
        raise UserError(f"{bundle_dir}: already exists; choose a new directory for the bundle of {client!r}")
    st = load_server_state(state_dir)
    if client in st.clients and not replace:
        raise UserError(f"client {client!r} is already enrolled in {st.federation}; re-enrol with replace to issue a "
                        f"new key (its old bundle then stops working)")
    key = _keys.generate_key()
    st.clients[client] = EnrolledClient(client, key.public_key(), samples)
    _write_enrolment(st)
    return write_bundle(bundle_dir, federation=st.federation, client=client, samples=samples, client_key=key,
                        server_key=st.public_key, drop=drop)


# -- client side ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Bundle:
    path: Path
    federation: str
    client: str
    samples: int
    key: _keys.Ed25519PrivateKey            # the client's own
    server_key: _keys.Ed25519PublicKey

    @property
    def public_key(self) -> _keys.Ed25519PublicKey:
        return self.key.public_key()


def write_bundle(bundle_dir: Path, *, federation: str, client: str, samples: int, client_key: _keys.Ed25519PrivateKey,
                 server_key: _keys.Ed25519PublicKey, drop: Path | None = None) -> Bundle:
    """Write a bundle directory atomically: it is assembled under a temporary name beside it and renamed into place."""
    bundle_dir = Path(bundle_dir)
    client, federation = check_client_id(client), check_federation_id(federation)
    samples = _check_samples(samples, f"client {client}")
    _refuse_inside_drop(bundle_dir, drop, "the bundle directory")
    if os.path.lexists(bundle_dir):
        raise UserError(f"{bundle_dir}: already exists; choose a new directory for the bundle of {client!r}")
    bundle_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path_for(bundle_dir)
    os.mkdir(tmp, 0o700)
    try:
        _keys.save_private_key(tmp / CLIENT_KEY, client_key)
        doc = {"modfl_drop_bundle": _VERSION, "federation": federation, "client": client, "samples": samples,
               "client_key": _keys.public_hex(client_key), "server_key": _keys.public_hex(server_key),
               "server_fingerprint": _keys.fingerprint(server_key)}
        atomic_write(tmp / BUNDLE, (json.dumps(doc, indent=2, sort_keys=True) + "\n").encode(), mode=0o600)
        os.rename(tmp, bundle_dir)     # onto a path that did not exist: the bundle appears whole or not at all
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    fsync_dir(bundle_dir.parent)
    return Bundle(bundle_dir, federation, client, samples, client_key, server_key)


def read_bundle(bundle_dir: Path) -> Bundle:
    bundle_dir = Path(bundle_dir)
    hint = "pass the directory written by `modfl drop enroll`"
    if not bundle_dir.is_dir():
        raise UserError(f"{bundle_dir}: no such bundle directory; {hint}")
    where = bundle_dir / BUNDLE
    doc = _read_json(where, "bundle file", hint)
    try:
        federation = check_federation_id(doc["federation"])
        client = check_client_id(doc["client"])
        samples = _check_samples(doc["samples"], f"{where}")
        server_key = _keys.public_from_hex(doc["server_key"], f"{where}: server_key")
        recorded = doc["client_key"]
    except (KeyError, TypeError):
        raise UserError(f"{where}: garbled bundle file (missing fields); {hint}") from None
    key = _keys.load_private_key(bundle_dir / CLIENT_KEY)
    if _keys.public_hex(key) != recorded:
        raise UserError(f"{bundle_dir}: {CLIENT_KEY} does not belong to {BUNDLE} (files from two bundles?); "
                        f"{hint}")
    return Bundle(bundle_dir, federation, client, samples, key, server_key)
