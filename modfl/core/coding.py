"""Coding messages with codecs: what a client and the server each keep so that compressed messages stay exact
(docs/architecture.md, "Codecs").

* **Uplink.** A client encodes its update module by module (`encode_message`); with error feedback it adds the residual
  it did not send last time and keeps the new one (client state: in its checkpoints and state directory). The server
  decodes (`decode_message`) after checking the message's exact layout; S_m and the mean are taken over the decoded
  updates, the ones it actually aggregates.
* **Downlink.** A coded downlink carries the *change* of a module since the copy every receiver holds (the mirror),
  and both sides apply the same decoded tensors: the server adopts mirror + decoded as its global model and each
  client sets its copy to the same sum, so the server's model and every client's are bitwise equal. A receiver whose
  copy is not the server's mirror (it missed a downlink, or has never had one) gets values instead, uncompressed; so
  does every receiver of that message, so one message serves the phase.

Stochastic rounding draws from a generator seeded by (run, direction, round, phase, client, module), so a resumed run
and every transport draw the same numbers.
"""

from __future__ import annotations

from typing import Iterable, Mapping, Sequence

import torch

from modfl.core.codec import (GROUP, KEYS_PART, NONE, CodecError, CodecMap, Codecs, by_module, check_layout, expected_layout,
                              flat, group_name, layout_bytes, split_like)
from modfl.core.seeding import derive_seed

State = dict[str, torch.Tensor]


class KeySpace:
    """The model's travelling keys in state-dict order (the key-index header refers to it), their modules, shapes and
    dtypes: the same on the server and on every client, since both build the same model."""

    def __init__(self, state: Mapping[str, torch.Tensor], key_module: Mapping[str, str]):
        self.keys = [k for k in state if k in key_module]
        self.index = {k: i for i, k in enumerate(self.keys)}
        self.key_module = dict(key_module)
        self.shapes = {k: tuple(state[k].shape) for k in self.keys}
        self.dtypes = {k: state[k].dtype for k in self.keys}

    def layout(self, keys: Sequence[str], codecs: CodecMap):
        return expected_layout(keys, self.key_module, self.shapes, self.dtypes, codecs)


def _generator(codec, seed_parts: Sequence, module: str) -> torch.Generator | None:
    if not codec.stochastic:
        return None
    g = torch.Generator()
    g.manual_seed(derive_seed(*seed_parts, module))
    return g


def encode_message(values: Mapping[str, torch.Tensor], keys: Sequence[str], space: KeySpace, codecs: CodecMap,
                   seed_parts: Sequence, residual: State | None = None) -> tuple[State, State]:
    """(message, decoded): the message for `keys` (in that order) and, per key, what the receiver will decode. With
    error feedback (`codec.error_feedback` and a `residual` store) the residual is added before encoding and replaced
    by what was not sent."""
    message: State = {}
    decoded: State = {}
    for mod, ks in by_module(keys, space.key_module).items():
        codec = codecs.of(mod)
        if codec.identity:
            for k in ks:
                message[k] = values[k]
                decoded[k] = values[k]
            continue
        feedback = codec.error_feedback and residual is not None
        x = flat([values[k] + residual[k] if feedback and k in residual else values[k] for k in ks])
        parts = codec.encode(x, _generator(codec, seed_parts, mod))
        xhat = codec.decode(parts, x.numel())
        if feedback:
            for k, r in zip(ks, (x - xhat).split([values[k].numel() for k in ks])):
                residual[k] = r.view(values[k].shape).clone()
        message[group_name(mod, KEYS_PART)] = torch.tensor([space.index[k] for k in ks], dtype=torch.int32)
        message.update({group_name(mod, p): t for p, t in parts.items()})
        decoded.update(zip(ks, split_like(xhat, [values[k] for k in ks])))
    return message, decoded


def decode_message(message: Mapping[str, torch.Tensor], keys: Sequence[str], space: KeySpace, codecs: CodecMap,
                   who: str) -> tuple[State, set[str]]:
    """(tensors per key, the keys that came coded) of a message that must carry exactly `keys`, in that order."""
    check_layout(message, space.layout(keys, codecs), who)
    out: State = {}
    coded: set[str] = set()
    for mod, ks in by_module(keys, space.key_module).items():
        codec = codecs.of(mod)
        if codec.identity:
            out.update({k: message[k] for k in ks})
            continue
        want = [space.index[k] for k in ks]
        if message[group_name(mod, KEYS_PART)].tolist() != want:
            raise CodecError(f"{who}: module {mod}'s coded group lists other keys than the phase's")
        parts = {n[len(group_name(mod, "")):]: t for n, t in message.items() if n.startswith(group_name(mod, ""))
                 and n != group_name(mod, KEYS_PART)}
        numel = sum(torch.Size(space.shapes[k]).numel() for k in ks)
        xhat = codec.decode(parts, numel)
        if xhat.shape != (numel,) or not torch.isfinite(xhat).all():
            raise CodecError(f"{who}: module {mod}'s coded values decode to a wrong or non-finite vector")
        out.update(zip(ks, xhat.split([torch.Size(space.shapes[k]).numel() for k in ks])))
        for k in ks:
            out[k] = out[k].view(space.shapes[k]).to(space.dtypes[k])
        coded.update(ks)
    return out, coded


def message_keys(message: Mapping[str, torch.Tensor], space: KeySpace, who: str) -> list[str]:
    """The keys a downlink carries: its plain tensors' names and its coded groups' key headers."""
    keys = [n for n in message if not n.startswith(GROUP)]
    unknown = [k for k in keys if k not in space.index]
    if unknown:
        raise CodecError(f"{who}: message names unknown keys {unknown[:3]}")
    for n, t in message.items():
        if n.startswith(GROUP) and n.endswith("/" + KEYS_PART):
            idx = t.tolist() if t.dtype == torch.int32 and t.dim() == 1 else None
            if idx is None or not all(0 <= i < len(space.keys) for i in idx):
                raise CodecError(f"{who}: {n} is not a list of key indices of this model")
            keys += [space.keys[i] for i in idx]
    return keys


class ClientCoding:
    """A client's side of the codecs: its mirror of the server's model (the copy coded downlinks change) and its
    error-feedback residuals. Both are client state (`state_dict` / `load_state_dict`, under `codec/`)."""

    def __init__(self, codecs: Codecs, space: KeySpace, initial: Mapping[str, torch.Tensor], modules: Sequence[str]):
        self.codecs, self.down, self.space, self.modules = codecs, codecs.down, space, tuple(modules)
        self.mirror: State = {k: initial[k].detach().clone() for k in space.keys}
        self.residual: State = {}

    def receive(self, message: Mapping[str, torch.Tensor], state: State, who: str = "downlink") -> None:
        """Apply a downlink to `state`: plain tensors are values, coded groups changes added to the mirror. One module
        may arrive partly as values (keys this client had not held) and partly coded."""
        plain = {n: t for n, t in message.items() if not n.startswith(GROUP)}
        groups = {n: t for n, t in message.items() if n.startswith(GROUP)}
        values, _ = decode_message(plain, message_keys(plain, self.space, who), self.space, CodecMap(), who)
        coded_keys = message_keys(groups, self.space, who)
        modules = {self.space.key_module[k] for k in coded_keys}
        if any(self.down.of(m).identity for m in modules):
            raise CodecError(f"{who}: a coded group for a module this run sends uncoded")
        changes, _ = decode_message(groups, coded_keys, self.space,
                                    CodecMap(NONE, {m: self.down.of(m) for m in modules}), who)
        for k, v in values.items():
            self.mirror[k].copy_(v)
            state[k].copy_(v)
        for k, v in changes.items():
            self.mirror[k].copy_(self.mirror[k] + v)
            state[k].copy_(self.mirror[k])

    def encode_upload(self, update: Mapping[str, torch.Tensor], keys: Sequence[str], values: bool,
                      trained: Sequence[str], seed_parts: Sequence) -> State:
        """The upload message of a phase that trains `trained`. `values`: the phase uploads values; coded modules then
        send their change since the mirror (the server's copy), plain ones their values as before."""
        up = self.codecs.uplink(trained, self.modules)
        if values:
            update = {k: (update[k] - self.mirror[k]) if not up.of(self.space.key_module[k]).identity
                      else update[k] for k in keys}
        message, _ = encode_message(update, keys, self.space, up, seed_parts, self.residual)
        return message

    def state_dict(self) -> State:
        out = {f"codec/mirror/{k}": v for k, v in self.mirror.items()}
        out.update({f"codec/residual/{k}": v for k, v in self.residual.items()})
        return out

    def load_state_dict(self, tensors: Mapping[str, torch.Tensor]) -> None:
        for name, v in tensors.items():
            kind, _, key = name[len("codec/"):].partition("/")
            if kind == "mirror" and key in self.mirror:
                self.mirror[key].copy_(v)
            elif kind == "residual" and key in self.space.index:
                self.residual[key] = v.clone()


def split_codec_state(state: Mapping[str, torch.Tensor]) -> tuple[State, State]:
    """(model tensors, codec tensors) of a saved client state."""
    model = {k: v for k, v in state.items() if not k.startswith("codec/")}
    return model, {k: v for k, v in state.items() if k.startswith("codec/")}


class ServerCoding:
    """The server's side: which receivers hold its mirror of each key (versions), the mirror itself for keys whose
    down codec is not the identity, the downlink residuals, and the uplink decoding."""

    def __init__(self, codecs: Codecs, space: KeySpace, global_state: Mapping[str, torch.Tensor], run_seed: int,
                 modules: Sequence[str]):
        self.codecs, self.down, self.space, self.run_seed = codecs, codecs.down, space, run_seed
        self.modules = tuple(modules)
        down = codecs.down
        self.coded_down = [k for k in space.keys if not down.of(space.key_module[k]).identity]
        self.mirror: State = {k: global_state[k].detach().clone() for k in self.coded_down}
        self.residual: State = {}
        self.version: dict[str, int] = {k: 0 for k in space.keys}     # sends of each key so far
        self.held: dict[int, dict[str, int]] = {}                    # client -> key -> version it holds
        self.dirty: set[str] = set()                                 # keys the server changed since their last send

    def synced(self, clients: Iterable[int], key: str) -> bool:
        v = self.version[key]
        return all(self.held.get(c, {}).get(key, -1) == v for c in clients)

    def plan_down(self, keys: Sequence[str], clients: Sequence[int]) -> tuple[list[str], list[str]]:
        """(keys sent as values, keys sent coded) for a downlink of `keys` to `clients`."""
        coded = [k for k in keys if k in self.mirror and self.synced(clients, k) and self.version[k] > 0]
        coded_set = set(coded)
        return [k for k in keys if k not in coded_set], coded

    def uplink(self, trained: Sequence[str]) -> CodecMap:
        return self.codecs.uplink(trained, self.modules)

    def phase_bytes(self, download: Sequence[str], broadcast: Sequence[str], upload: Sequence[str],
                    trained: Sequence[str], clients: Sequence[int]) -> tuple[int, int]:
        """(bytes down, bytes up) per participant of a phase, exactly as its messages will count: the download as the
        sync state says now, the broadcast after it (every participant then holds the downloaded keys' mirror)."""
        none = CodecMap()
        plain, coded = self.plan_down(download, clients)
        down = layout_bytes(self.space.layout(plain, none)) + layout_bytes(self.space.layout(coded, self.down))
        after = set(download)
        bc_coded = [k for k in broadcast if k in self.mirror and (k in after or (self.synced(clients, k)
                                                                                 and self.version[k] > 0))]
        bc_plain = [k for k in broadcast if k not in set(bc_coded)]
        down += layout_bytes(self.space.layout(bc_plain, none)) + layout_bytes(self.space.layout(bc_coded, self.down))
        return down, layout_bytes(self.space.layout(upload, self.uplink(trained)))

    def send(self, keys: Sequence[str], clients: Sequence[int], global_state: State, seed_parts: Sequence) -> State:
        """The downlink message; the server adopts what the receivers will hold (global_state changes in place)."""
        plain, coded = self.plan_down(keys, clients)
        message: State = {k: global_state[k] for k in plain}
        if coded:
            change = {k: global_state[k].to(torch.float32) - self.mirror[k].to(torch.float32) for k in coded}
            part, decoded = encode_message(change, coded, self.space, self.down, (self.run_seed, *seed_parts),
                                           self.residual)
            message.update(part)
            for k in coded:
                # the same sum in the same dtype as the receivers' (decode_message casts to the key's dtype)
                self.mirror[k].copy_(self.mirror[k] + decoded[k].to(self.space.dtypes[k]))
                global_state[k].copy_(self.mirror[k])
        for k in plain:
            if k in self.mirror:
                self.mirror[k].copy_(global_state[k])
        self.delivered(keys, clients)
        return message

    def delivered(self, keys: Sequence[str], clients: Sequence[int]) -> None:
        """`keys` reached `clients`: they now hold the mirror's next version (also what `modfl cost` simulates)."""
        for k in keys:
            self.version[k] += 1
            for c in clients:
                self.held.setdefault(c, {})[k] = self.version[k]
            self.dirty.discard(k)

    def forget(self, clients: Iterable[int]) -> None:
        """These clients may not have applied the last downlinks (absent at a deadline): send them values next."""
        for c in clients:
            self.held.pop(c, None)

    def changed(self, keys: Iterable[str]) -> None:
        """The server changed these keys of its model (an aggregate was applied)."""
        self.dirty.update(keys)

    def decode_upload(self, message: Mapping[str, torch.Tensor], keys: Sequence[str], trained: Sequence[str],
                      who: str) -> tuple[State, set]:
        return decode_message(message, keys, self.space, self.uplink(trained), who)

    def check_values_base(self, clients: Sequence[int], keys: Sequence[str], trained: Sequence[str],
                          where: str) -> None:
        """A coded upload of values is a change since the client's mirror: every participant must hold the server's
        current value of each coded key."""
        up = self.uplink(trained)
        for k in keys:
            if up.of(self.space.key_module[k]).identity:
                continue
            if k in self.dirty or not self.synced(clients, k):
                raise CodecError(f"{where}: a codec on uploaded values needs every participant to hold the server's "
                                 f"current {k}; this strategy uploads values of keys it has not sent them - use "
                                 "--codec none for it")

    def state_dict(self) -> tuple[State, dict]:
        tensors = {f"mirror/{k}": v for k, v in self.mirror.items()}
        tensors.update({f"residual/{k}": v for k, v in self.residual.items()})
        meta = {"version": self.version, "held": {str(c): h for c, h in self.held.items()},
                "dirty": sorted(self.dirty)}
        return tensors, meta

    def load_state_dict(self, tensors: Mapping[str, torch.Tensor], meta: Mapping) -> None:
        for name, v in tensors.items():
            kind, _, key = name.partition("/")
            if kind == "mirror" and key in self.mirror:
                self.mirror[key].copy_(v)
            elif kind == "residual":
                self.residual[key] = v.clone()
        self.version = {k: int(v) for k, v in meta["version"].items()}
        self.held = {int(c): {k: int(v) for k, v in h.items()} for c, h in meta["held"].items()}
        self.dirty = set(meta.get("dirty", ()))
