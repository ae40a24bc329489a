"""What travels in a Flower Message for modfl: the records of each message kind, and their conversion to and from torch.

Server -> client (`RecordDict`):
  "modfl"          ConfigRecord: the kind's fields (below) and the federation's config hash
  "broadcast-<i>"  ArrayRecord: the i-th broadcast the client has not received yet (applied first, in order)
  "download"       ArrayRecord: a phase's download (kind "train")
  "state"          ArrayRecord: a client's whole local state (kind "query.restore", on resume)
Client -> server: "modfl" ConfigRecord (hello: partition id and samples), "update" ArrayRecord + "metrics"
MetricRecord (train), "state" ArrayRecord (query.state).

Tensors become `.npy` bytes inside Flower's `Array` (numpy save/load with pickling disabled; bfloat16 as its 16-bit
pattern); nothing here pickles. With codecs the records hold the messages the loop made: coded groups travel under their
own names (`@module/keys`, `@module/q`, ...), and a reply is checked against the phase's exact layout.
ConfigRecord values cannot be None or empty lists (an empty list breaks `count_bytes` in flwr 1.42), so key lists are
left out when empty and `train-keys-set` says whether `train_keys` was given at all.
"""

from __future__ import annotations

import json
from typing import Mapping

import numpy as np
import torch

from modfl.engines.flower import require_flower

require_flower()

from flwr.app import Array, ArrayRecord, ConfigRecord, MetricRecord, RecordDict  # noqa: E402

from modfl.core.codec import check_layout  # noqa: E402
from modfl.core.transport import PhaseWork, Reply  # noqa: E402
from modfl.errors import UserError  # noqa: E402

HELLO = "query.hello"
TRAIN = "train"
STATE = "query.state"
RESTORE = "query.restore"
APPLY = "query.apply"
KINDS = (HELLO, TRAIN, STATE, RESTORE, APPLY)


# -- tensors -------------------------------------------------------------------------------------------------------------
# numpy has no bfloat16: such a tensor travels as the .npy of its 16-bit pattern (int16), its Array's dtype saying
# "bfloat16", and comes back bit for bit (a `bf16` codec's values, a bfloat16 model's tensors)
BF16 = "bfloat16"


def _array(k: str, t: torch.Tensor) -> Array:
    t = t.detach().to("cpu").contiguous()
    if t.dtype == torch.bfloat16:
        a = Array(t.view(torch.int16).numpy())
        return Array(dtype=BF16, shape=a.shape, stype=a.stype, data=a.data)
    try:
        return Array(t.numpy())
    except TypeError:
        raise UserError(f"tensor {k} has dtype {t.dtype}, which Flower's numpy arrays cannot carry; use a float32, "
                        "float16 or bfloat16 model with --transport flower") from None


def to_record(tensors: Mapping[str, torch.Tensor]) -> ArrayRecord:
    """An ArrayRecord holding `tensors` in their order (CPU copies). Names travel as they are: a codec's coded groups
    (`@module/part`) too - Flower keeps an ArrayRecord's names as JSON strings."""
    return ArrayRecord({k: _array(k, t) for k, t in tensors.items()})


def _tensor(a: Array) -> torch.Tensor:
    # np.load over a byte buffer gives a read-only view; torch needs memory it may own and write
    t = torch.from_numpy(np.array(a.numpy(), copy=True))
    if a.dtype == BF16:
        if t.dtype != torch.int16:
            raise UserError(f"an array labelled {BF16} holds {t.dtype} data; is the other side another modfl?")
        t = t.view(torch.bfloat16)
    return t


def from_record(record: ArrayRecord) -> dict[str, torch.Tensor]:
    return {k: _tensor(a) for k, a in record.items()}


def tensor_bytes(tensors: Mapping[str, torch.Tensor]) -> int:
    """Payload bytes as modfl's ledger counts them: numel x element size."""
    return int(sum(t.numel() * t.element_size() for t in tensors.values()))


def array_record_bytes(record: ArrayRecord) -> int:
    """The tensor payload of an ArrayRecord (numel x element size), read from its arrays' shapes and dtypes."""
    return int(sum(int(np.prod(a.shape, dtype=np.int64)) * (2 if a.dtype == BF16 else np.dtype(a.dtype).itemsize)
                   for a in record.values()))


def record_bytes(content: RecordDict) -> int:
    """Bytes of a message's records as Flower counts them (`count_bytes`: .npy headers and key strings included)."""
    return int(sum(r.count_bytes() for r in content.values()))


# -- config records ------------------------------------------------------------------------------------------------------
def _put_list(rec: ConfigRecord, key: str, items) -> None:
    items = [str(x) for x in items]
    if items:
        rec[key] = items


def _get_list(rec: ConfigRecord, key: str) -> tuple[str, ...]:
    return tuple(rec[key]) if key in rec else ()


def work_config(work: PhaseWork, config_hash: str) -> ConfigRecord:
    rec = ConfigRecord({"config-hash": config_hash, "round": int(work.round), "phase-index": int(work.phase_index),
                        "phase-name": work.phase_name, "local-epochs": int(work.local_epochs),
                        "upload-values": bool(work.upload_values), "train-keys-set": work.train_keys is not None})
    _put_list(rec, "train-modules", work.train_modules)
    _put_list(rec, "train-keys", work.train_keys or ())
    _put_list(rec, "upload-keys", work.upload_keys)
    return rec


def parse_work(rec: ConfigRecord, download: Mapping[str, torch.Tensor], client_id: int) -> PhaseWork:
    return PhaseWork(round=int(rec["round"]), phase_index=int(rec["phase-index"]), phase_name=str(rec["phase-name"]),
                     clients=(client_id,), download=dict(download), train_modules=_get_list(rec, "train-modules"),
                     train_keys=_get_list(rec, "train-keys") if rec["train-keys-set"] else None,
                     upload_keys=_get_list(rec, "upload-keys"), local_epochs=int(rec["local-epochs"]),
                     upload_values=bool(rec["upload-values"]))


def server_content(kind: str, config_hash: str, *, broadcasts=(), download=None, state=None, config: dict | None = None,
                   work: PhaseWork | None = None, threads: int = 0, msg_id: str | None = None) -> RecordDict:
    """The RecordDict of one server -> client message. `threads` > 0: the run's torch thread count, which the node
    sets before it computes anything (so it computes what the memory engine does, whatever its own default).
    `msg_id`: the message's own id, the same when it is sent again (a node that answered it already answers it again
    from the state it had before it)."""
    rec = work_config(work, config_hash) if kind == TRAIN else ConfigRecord({"config-hash": config_hash})
    if threads > 0:
        rec["threads"] = int(threads)
    if msg_id is not None:
        rec["msg-id"] = msg_id
    if config is not None:
        # the resolved modfl config, from which the client builds its node (JSON: a ConfigRecord holds no dicts)
        rec["config"] = json.dumps(config, sort_keys=True)
    content = RecordDict({"modfl": rec})
    for i, b in enumerate(broadcasts):
        content[f"broadcast-{i}"] = to_record(b)
    if download is not None:
        content["download"] = to_record(download)
    if state is not None:
        content["state"] = to_record(state)
    return content


def broadcasts_of(content: RecordDict) -> list[dict[str, torch.Tensor]]:
    out = []
    i = 0
    while f"broadcast-{i}" in content:
        out.append(from_record(content[f"broadcast-{i}"]))
        i += 1
    return out


# -- replies -------------------------------------------------------------------------------------------------------------
def reply_content(reply: Reply) -> RecordDict:
    # ints stay ints (a MetricRecord holds both), so the loop sees the same metrics as from the in-memory engine
    metrics = {k: v for k, v in reply.metrics.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    metrics.update({"num-examples": int(reply.num_samples), "seconds": float(reply.seconds)})
    return RecordDict({"update": to_record(reply.update), "metrics": MetricRecord(metrics)})


def parse_reply(content: RecordDict, client_id: int, upload_layout: Mapping[str, tuple]) -> Reply:
    """The reply of a train message, its update exactly `upload_layout` (name -> (shape, dtype): the upload keys, or
    with a codec its coded groups; `PhaseWork.upload_layout`), else a one-line UserError. The server decodes it."""
    if "update" not in content or "metrics" not in content:
        raise UserError(f"client {client_id} answered without an update or metrics record")
    update = from_record(content["update"])
    extra, missing = sorted(set(update) - set(upload_layout)), sorted(set(upload_layout) - set(update))
    if extra or missing:
        raise UserError(f"client {client_id}'s update has the wrong keys for the phase and codec (missing "
                        f"{missing[:3]}, unexpected {extra[:3]}); is it running another version of the model?")
    shaped = {n: v for n, v in upload_layout.items() if v is not None}      # None: any shape and dtype
    check_layout({n: update[n] for n in shaped}, shaped, f"client {client_id}'s update")
    m = dict(content["metrics"])
    samples = int(m.pop("num-examples"))
    seconds = float(m.pop("seconds", 0.0))
    return Reply(client_id, samples, update, seconds, m)
