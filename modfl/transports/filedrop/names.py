"""Identifiers that end up in file names and metadata: client ids and federation ids (docs/filedrop.md, "File names").

Both become path components, so they are restricted to a charset that is safe on every file system a drop may live on
(ext4, NFS, FAT on a USB stick, Syncthing on Windows): lower-case letters, digits, `_` and `-`, starting with a letter or
digit, at most 32 characters. Anything else — `..`, `/`, a leading dot (hidden or temporary), upper case (FAT folds case,
so `C1` and `c1` would share an outbox), spaces, unicode look-alikes — is refused with one line.
"""

from __future__ import annotations

import re

from modfl.errors import UserError

ID_RE = re.compile(r"^[a-z0-9][a-z0-9_-]{0,31}$")
SERVER = "server"     # the sender name of everything the server signs; reserved, so no client can be called that


def is_safe_id(text: object) -> bool:
    return isinstance(text, str) and ID_RE.fullmatch(text) is not None


def check_client_id(text: object) -> str:
    if not is_safe_id(text):
        raise UserError(f"invalid client id {str(text)[:64]!r}: use 1-32 characters of a-z, 0-9, '_' or '-', "
                        f"starting with a letter or digit (e.g. 'robot-01')")
    if text == SERVER:
        raise UserError(f"invalid client id {text!r}: '{SERVER}' is reserved for the server; choose another name")
    return text


def check_federation_id(text: object) -> str:
    if not is_safe_id(text):
        raise UserError(f"invalid federation id {str(text)[:64]!r}: use 1-32 characters of a-z, 0-9, '_' or '-', "
                        f"starting with a letter or digit")
    return text


def check_sender(text: object) -> str:
    """`server` or a client id."""
    return SERVER if text == SERVER else check_client_id(text)
