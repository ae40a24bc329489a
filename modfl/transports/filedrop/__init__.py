"""The file-drop wire and security layer (docs/filedrop.md): keys, signed safetensors messages, the drop's layout,
enrolment bundles and quarantine. It knows nothing of strategies or models; the filedrop transport builds on it."""

from modfl.transports.filedrop.atomic import atomic_write, is_temp_name
from modfl.transports.filedrop.enrolment import (
    Bundle, EnrolledClient, ServerState, enroll, init_server_state, load_server_state, new_federation_id, read_bundle,
    write_bundle,
)
from modfl.transports.filedrop.keys import (
    fingerprint, generate_key, load_private_key, public_from_hex, public_hex, save_private_key,
)
from modfl.transports.filedrop.layout import (
    DropLayout, inside, resolve, scan, scan_links,
)
from modfl.transports.filedrop.message import (
    DEFAULT_LIMITS, Incomplete, Limits, Message, Rejected, digest, open_message, pack, peek, publish, spec_of,
    tensors_digest,
)
from modfl.transports.filedrop.names import SERVER, check_client_id, check_federation_id, is_safe_id
from modfl.transports.filedrop.quarantine import QuarantineEntry, list_quarantine, quarantine
