"""Ed25519 keys of the server and the clients (docs/filedrop.md, "Security model").

Private keys are PKCS#8 PEM files, mode 0600, written atomically and never placed in the drop. Public keys travel as
64 hex characters (the raw 32 bytes) in JSON; a fingerprint is the first 16 hex characters of their SHA-256, grouped
for reading aloud when an operator checks a bundle against the server.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

from cryptography.exceptions import InvalidSignature, UnsupportedAlgorithm
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from modfl.errors import UserError
from modfl.transports.filedrop.atomic import atomic_write

__all__ = [
    "Ed25519PrivateKey", "Ed25519PublicKey", "generate_key", "save_private_key", "load_private_key",
    "private_key_pem", "private_key_from_pem", "public_hex", "public_from_hex", "fingerprint", "sign", "verify",
]

_HEX64 = re.compile(r"^[0-9a-f]{64}$")
# Exactly one spelling per signature: bytes.fromhex alone would also take upper case and spaces, and a file whose bytes
# differ must never verify as the same message.
_HEX128 = re.compile(r"^[0-9a-f]{128}$")


def generate_key() -> Ed25519PrivateKey:
    return Ed25519PrivateKey.generate()


def private_key_pem(key: Ed25519PrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def private_key_from_pem(data: bytes, where: str) -> Ed25519PrivateKey:
    """Parse a PEM private key; `where` names the file in the one-line error."""
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except TypeError:
        raise UserError(f"{where}: the private key is encrypted; modfl needs an unencrypted Ed25519 key "
                        f"(as written by `modfl drop init`/`enroll`)") from None
    except (ValueError, UnsupportedAlgorithm):
        raise UserError(f"{where}: not a PEM private key (garbled or a different file); "
                        f"use the key file written by `modfl drop init`/`enroll`") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise UserError(f"{where}: the private key is {type(key).__name__.replace('_', '')}, not Ed25519; "
                        f"use the key file written by `modfl drop init`/`enroll`")
    return key


def save_private_key(path: Path, key: Ed25519PrivateKey, *, overwrite: bool = False) -> None:
    """Write the key as PEM, mode 0600, atomically. An existing key is never replaced unless `overwrite`: losing the
    server's key orphans every enrolled robot."""
    path = Path(path)
    try:
        atomic_write(path, private_key_pem(key), mode=0o600, overwrite=overwrite)
    except FileExistsError:
        raise UserError(f"{path}: a key file already exists; refusing to overwrite it (move it away first)") from None


def load_private_key(path: Path) -> Ed25519PrivateKey:
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise UserError(f"{path}: private key file not found; pass the path of the key written by "
                        f"`modfl drop init`/`enroll`") from None
    except IsADirectoryError:
        raise UserError(f"{path}: is a directory, not a private key file") from None
    except OSError as e:
        raise UserError(f"{path}: cannot read the private key ({e.strerror})") from None
    return private_key_from_pem(data, str(path))


def _public(key: Ed25519PrivateKey | Ed25519PublicKey) -> Ed25519PublicKey:
    return key.public_key() if isinstance(key, Ed25519PrivateKey) else key


def public_hex(key: Ed25519PrivateKey | Ed25519PublicKey) -> str:
    return _public(key).public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw).hex()


def public_from_hex(text: object, where: str = "public key") -> Ed25519PublicKey:
    if not isinstance(text, str) or not _HEX64.match(text):
        raise UserError(f"{where}: a public key must be 64 lowercase hex characters (32 bytes), got {str(text)[:80]!r}")
    return Ed25519PublicKey.from_public_bytes(bytes.fromhex(text))


def fingerprint(key: Ed25519PrivateKey | Ed25519PublicKey) -> str:
    """e.g. `3f2a-91c0-5b7e-d004`: short enough to compare by eye or over the phone."""
    h = hashlib.sha256(bytes.fromhex(public_hex(key))).hexdigest()[:16]
    return "-".join(h[i:i + 4] for i in range(0, 16, 4))


def sign(key: Ed25519PrivateKey, data: bytes) -> str:
    return key.sign(data).hex()


def verify(key: Ed25519PublicKey, signature_hex: str, data: bytes) -> bool:
    if not isinstance(signature_hex, str) or not _HEX128.match(signature_hex):
        return False
    sig = bytes.fromhex(signature_hex)
    try:
        key.verify(sig, data)
    except InvalidSignature:
        return False
    return True
