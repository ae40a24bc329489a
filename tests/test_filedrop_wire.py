"""The file-drop wire and security layer on real files: signed messages, tamper and truncation handling, header bombs,
pickles, ids and paths, keys, enrolment bundles, quarantine and atomic publish (docs/filedrop.md)."""

from __future__ import annotations

import json
import os
import pickle
import signal
import stat
import subprocess
import sys
import textwrap
import threading
import tracemalloc
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save

from modfl.errors import UserError
from modfl.transports.filedrop import (
    DropLayout, Incomplete, Limits, Rejected, check_client_id, digest, enroll, fingerprint, generate_key,
    init_server_state, inside, list_quarantine, load_private_key, load_server_state, open_message, pack, peek,
    public_from_hex, public_hex, publish, quarantine, read_bundle, resolve, save_private_key,
    scan, spec_of, tensors_digest,
)
from modfl.transports.filedrop.atomic import temp_path_for

FED = "fed-test"


@pytest.fixture(scope="module")
def server_key():
    return generate_key()


@pytest.fixture(scope="module")
def c1_key():
    return generate_key()


@pytest.fixture(scope="module")
def c2_key():
    return generate_key()


def _tensors():
    g = torch.Generator().manual_seed(0)
    return {
        "backbone.conv.weight": torch.randn(4, 3, 2, generator=g),
        "backbone.bn.running_mean": torch.randn(4, generator=g, dtype=torch.float64),
        "head.bias": torch.randn(5, generator=g).to(torch.bfloat16),
        "head.half": torch.randn(3, generator=g).to(torch.float16),
        "head.steps": torch.tensor([7, -1], dtype=torch.int64),
        "mask": torch.tensor([True, False, True]),
        "bytes": torch.tensor([1, 2, 3], dtype=torch.uint8),
        "scalar": torch.tensor(0.5),
        "empty": torch.zeros(0, 3),
    }


def _fields(**kw):
    f = dict(federation=FED, round=3, phase=1, phase_name="partial", sender="c1", base="ab" * 32,
             body={"samples": 12, "metrics": {"loss": 0.25}, "keys": ["backbone.conv.weight"]})
    f.update(kw)
    return f


def _expect(**kw):
    e = dict(federation=FED, kind="update", sender="c1", round=3, phase=1, base="ab" * 32)
    e.update(kw)
    return e


def _one_line(e: BaseException) -> None:
    assert "\n" not in str(e) and str(e)


# -- messages -----------------------------------------------------------------------------------------------------------
def test_round_trip_is_exact_deterministic_and_standard_safetensors(tmp_path, c1_key):
    t = _tensors()
    data = pack("update", t, _fields(), c1_key)
    assert data == pack("update", t, _fields(), c1_key)           # same content, same bytes
    p = tmp_path / "u.safetensors"
    publish(p, data)
    msg = open_message(p, c1_key.public_key(), _expect())
    assert (msg.kind, msg.federation, msg.round, msg.phase, msg.phase_name, msg.sender) == \
        ("update", FED, 3, 1, "partial", "c1")
    assert msg.body == {"samples": 12, "metrics": {"loss": 0.25}, "keys": ["backbone.conv.weight"]}
    assert set(msg.tensors) == set(t)
    for n in t:
        assert msg.tensors[n].dtype == t[n].dtype and torch.equal(msg.tensors[n], t[n]), n
    assert msg.payload == tensors_digest(t)
    assert msg.digest == digest(data) and len(msg.digest) == 64
    assert msg.payload.startswith("blake3:") and len(msg.payload) == len("blake3:") + 64
    assert msg.nbytes == len(data) == p.stat().st_size
    # any safetensors tool reads it (it is a plain safetensors file)
    plain = load_file(p)
    assert all(torch.equal(plain[n], t[n]) for n in t)
    assert peek(p)["round"] == "3"


def test_payload_digest_depends_on_content_not_layout():
    t = _tensors()
    reordered = dict(reversed(list(t.items())))
    assert tensors_digest(reordered) == tensors_digest(t)
    nc = {"x": torch.arange(12.0).reshape(3, 4).t()}                # non-contiguous view
    assert tensors_digest(nc) == tensors_digest({"x": nc["x"].contiguous()})
    assert tensors_digest({"x": torch.zeros(2, 3)}) != tensors_digest({"x": torch.zeros(3, 2)})
    assert tensors_digest({"x": torch.zeros(2)}) != tensors_digest({"x": torch.zeros(2, dtype=torch.float64)[:2].float().half()})
    assert tensors_digest({"x": torch.zeros(2)}) != tensors_digest({"y": torch.zeros(2)})


def test_payload_digest_matches_the_documented_encoding():
    """docs/filedrop.md: "blake3:" + BLAKE3(domain || per tensor in name order: len(d) || d || len(data) || data),
    d = JSON [name, dtype, shape]; recomputed here independently with json and the blake3 package."""
    import blake3
    names = {torch.float32: "F32", torch.float64: "F64", torch.bfloat16: "BF16", torch.float16: "F16",
             torch.int64: "I64", torch.bool: "BOOL", torch.uint8: "U8"}
    t = dict(_tensors(), **{"caf\u00e9 \"odd\" name": torch.ones(2)})
    h = blake3.blake3(b"modfl-drop-payload-v1\n")
    for n in sorted(t):
        d = json.dumps([n, names[t[n].dtype], list(t[n].shape)], separators=(",", ":"), ensure_ascii=True).encode()
        data = t[n].contiguous().reshape(-1).view(torch.uint8).numpy().tobytes()
        h.update(len(d).to_bytes(8, "little") + d + len(data).to_bytes(8, "little") + data)
    assert tensors_digest(t) == "blake3:" + h.hexdigest()


def _resigned(data: bytes, key, **meta) -> bytes:
    """`data` with metadata fields replaced and signed again with `key`, in canonical form: what another modfl version
    (or a sender choosing another digest) would write."""
    from modfl.transports.filedrop import message as m
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8:8 + n])
    md = dict(header.pop("__metadata__"), **meta)
    md["signature"] = m._keys.sign(key, m._signed_bytes(md))
    entries = {k: (v["dtype"], tuple(v["shape"])) for k, v in header.items()}
    raw, _, _ = m._header_bytes(entries, md)
    return len(raw).to_bytes(8, "little") + raw + data[8 + n:]


def test_an_old_or_unknown_payload_digest_is_rejected_with_its_reason_and_quarantined(tmp_path, c1_key):
    import hashlib
    t = _tensors()
    data = pack("update", t, _fields(), c1_key)
    lay = DropLayout(tmp_path / "drop")
    lay.create(["c1"])
    # a version-1 file: signed correctly, sha256 payload digest (the format before the BLAKE3 switch)
    h = hashlib.sha256(b"modfl-drop-payload-v1\n")
    v1 = _resigned(data, c1_key, modfl_drop="1", payload=h.hexdigest())
    # a current-version file whose payload names another algorithm (its signature is valid: the sender signed it)
    other = _resigned(data, c1_key, payload="sha512:" + "0" * 128)
    for blob, want in ((v1, "drop format version '1' (SHA-256 payload digests"),
                       (other, "payload digest algorithm 'sha512' is not supported (this modfl verifies blake3)")):
        p = lay.update_path("c1", 3, 1)
        p.write_bytes(blob)
        with pytest.raises(Rejected) as e:
            open_message(p, c1_key.public_key(), _expect())
        assert want in e.value.reason, e.value.reason
        assert quarantine(lay, p, e.value.reason) is not None and not p.exists()
    reasons = [e.reason for e in list_quarantine(lay)]
    assert len(reasons) == 2 and "version '2'" in reasons[0] and "blake3" in reasons[1]


def test_every_single_byte_flip_is_rejected_or_incomplete(tmp_path, c1_key):
    data = pack("update", _tensors(), _fields(), c1_key)
    n = int.from_bytes(data[:8], "little")
    p = tmp_path / "f.safetensors"
    outcomes = {"rejected": 0, "incomplete": 0}
    # every byte with one flip (header length, header JSON incl. signature/payload/body/round, data); a case flip
    # (0x20) and a full inversion on every fifth byte
    for pos in range(len(data)):
        for x in ((0x01, 0x20, 0xFF) if pos % 5 == 0 else (0x01,)):
            bad = bytearray(data)
            bad[pos] ^= x
            p.write_bytes(bad)
            try:
                open_message(p, c1_key.public_key(), _expect())
            except Rejected:
                outcomes["rejected"] += 1
            except Incomplete:
                outcomes["incomplete"] += 1
            else:
                pytest.fail(f"a flip of byte {pos} (^{x:#x}, {'header' if pos < 8 + n else 'data'}) was accepted")
    assert outcomes["rejected"] > len(data)      # almost everything is an outright rejection
    assert 8 + n < len(data)                     # the sample covered tensor data too


def test_truncation_is_incomplete_and_appended_bytes_rejected(tmp_path, c1_key):
    data = pack("update", _tensors(), _fields(), c1_key)
    n = int.from_bytes(data[:8], "little")
    p = tmp_path / "t.safetensors"
    for cut in (0, 1, 7, 8, 9, 8 + n // 2, 8 + n - 1, 8 + n, 8 + n + 1, len(data) - 1):
        p.write_bytes(data[:cut])
        with pytest.raises(Incomplete) as ei:
            open_message(p, c1_key.public_key(), _expect())
        _one_line(ei.value)
    for extra in (b"\0", b"x" * 1000):
        p.write_bytes(data + extra)
        with pytest.raises(Rejected, match="after the declared end"):
            open_message(p, c1_key.public_key(), _expect())


def test_signed_by_another_client_or_an_unenrolled_key_is_rejected(tmp_path, c1_key, c2_key):
    p = tmp_path / "u.safetensors"
    publish(p, pack("update", _tensors(), _fields(sender="c1"), c2_key))      # c2 pretends to be c1
    with pytest.raises(Rejected, match="signature does not verify"):
        open_message(p, c1_key.public_key(), _expect())
    publish(p, pack("update", _tensors(), _fields(sender="c1"), generate_key()))   # a stranger
    with pytest.raises(Rejected, match="signature does not verify"):
        open_message(p, c1_key.public_key(), _expect())
    publish(p, pack("update", _tensors(), _fields(sender="c2"), c2_key))      # c2's own file in c1's outbox
    with pytest.raises(Rejected, match="sender is 'c2', expected 'c1'"):
        open_message(p, c2_key.public_key(), _expect())


@pytest.mark.parametrize("field,value", [("federation", "fed-other"), ("round", 2), ("phase", 0),
                                         ("base", "cd" * 32), ("kind", "work")])
def test_wrong_federation_round_phase_base_or_kind_is_rejected(tmp_path, c1_key, field, value):
    p = tmp_path / "u.safetensors"
    publish(p, pack("update", _tensors(), _fields(), c1_key))
    with pytest.raises(Rejected, match=f"{field} is") as ei:
        open_message(p, c1_key.public_key(), _expect(**{field: value}))
    _one_line(ei.value)
    # None opts out of a check explicitly, and the same file then opens
    assert open_message(p, c1_key.public_key(), _expect(**{field: None})).round == 3


def test_replay_of_last_rounds_update_is_rejected(tmp_path, c1_key):
    """The update of round 2 answered the work of round 2: copying it into round 3's place fails on round and base."""
    old = tmp_path / "r0002-p1.update.safetensors"
    publish(old, pack("update", _tensors(), _fields(round=2, base="11" * 32), c1_key))
    replay = tmp_path / "r0003-p1.update.safetensors"
    replay.write_bytes(old.read_bytes())
    with pytest.raises(Rejected, match="stale or replayed"):
        open_message(replay, c1_key.public_key(), _expect(round=3, base="22" * 32))
    with pytest.raises(Rejected, match="base is .*stale or replayed"):
        open_message(replay, c1_key.public_key(), _expect(round=None, base="22" * 32))


def test_expect_must_state_every_binding_field(tmp_path, c1_key):
    p = tmp_path / "u.safetensors"
    publish(p, pack("update", _tensors(), _fields(), c1_key))
    with pytest.raises(ValueError, match="base"):
        open_message(p, c1_key.public_key(), {k: v for k, v in _expect().items() if k != "base"})


def test_pickle_and_torch_save_files_are_rejected_never_unpickled(tmp_path, c1_key):
    marker = tmp_path / "unpickled.txt"

    class Bomb:                       # unpickling this creates `marker`
        def __reduce__(self):
            return (open, (str(marker), "w"))

    zip_pt = tmp_path / "r0003-p1.update.pt"
    torch.save({"w": torch.zeros(3)}, zip_pt)
    raw_pickle = tmp_path / "raw.safetensors"
    raw_pickle.write_bytes(pickle.dumps({"w": Bomb()}, protocol=2))
    legacy = tmp_path / "legacy.safetensors"
    torch.save({"w": torch.zeros(3)}, legacy, _use_new_zipfile_serialization=False)
    for p in (zip_pt, raw_pickle, legacy):
        with pytest.raises(Rejected, match="pickle") as ei:
            open_message(p, c1_key.public_key(), _expect())
        _one_line(ei.value)
    assert not marker.exists()


def test_header_bombs_are_rejected_before_anything_is_allocated(tmp_path, c1_key):
    huge = tmp_path / "bomb.safetensors"
    huge.write_bytes((2 ** 60).to_bytes(8, "little") + b"{}")
    claim = tmp_path / "claim.safetensors"
    with open(claim, "wb") as f:                  # a real 100 MB-plus file (sparse) claiming a 100 MB JSON header
        f.write((100_000_000).to_bytes(8, "little") + b'{"__metadata__":')
        f.truncate(100_000_100)
    for p in (huge, claim):
        tracemalloc.start()
        try:
            with pytest.raises(Rejected, match="header claims"):
                open_message(p, c1_key.public_key(), _expect())
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        assert peak < 1 << 20, peak


def test_size_limits_apply_before_reading(tmp_path, c1_key):
    data = pack("update", _tensors(), _fields(), c1_key)
    p = tmp_path / "u.safetensors"
    publish(p, data)
    with pytest.raises(Rejected, match="more than the limit"):
        open_message(p, c1_key.public_key(), _expect(), Limits(max_file_bytes=len(data) - 1))
    with pytest.raises(Rejected, match="header claims"):
        open_message(p, c1_key.public_key(), _expect(), Limits(max_header_bytes=64))
    with pytest.raises(Rejected, match="tensors, more than the limit"):
        open_message(p, c1_key.public_key(), _expect(), Limits(max_tensors=3))


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
def test_non_finite_values_are_rejected(tmp_path, c1_key, bad):
    t = _tensors()
    t["backbone.conv.weight"][1, 2, 0] = bad
    p = tmp_path / "u.safetensors"
    publish(p, pack("update", t, _fields(), c1_key))                  # correctly signed by its sender
    with pytest.raises(Rejected, match="non-finite"):
        open_message(p, c1_key.public_key(), _expect())
    t2 = _tensors()
    t2["head.bias"][0] = bad                                            # bfloat16 too
    publish(p, pack("update", t2, _fields(), c1_key))
    with pytest.raises(Rejected, match="non-finite"):
        open_message(p, c1_key.public_key(), _expect())


def test_large_finite_values_whose_sum_overflows_are_accepted(tmp_path, c1_key):
    """The finiteness check's fast path is a sum; an overflowing sum of finite values must fall back, not reject."""
    t = {"big": torch.full((4,), 3e38), "half": torch.full((3,), 60000.0, dtype=torch.float16),
         "neg": torch.tensor([-3e38, -3e38, 3e38])}
    assert not torch.isfinite(t["big"].sum()) and not torch.isfinite(t["half"].sum())
    p = tmp_path / "u.safetensors"
    publish(p, pack("update", t, _fields(), c1_key))
    msg = open_message(p, c1_key.public_key(), _expect())
    assert all(torch.equal(msg.tensors[n], t[n]) for n in t)


def test_expected_names_shapes_and_dtypes(tmp_path, c1_key):
    t = _tensors()
    p = tmp_path / "u.safetensors"
    publish(p, pack("update", t, _fields(), c1_key))
    assert open_message(p, c1_key.public_key(), _expect(), spec=spec_of(t)).tensors.keys() == t.keys()
    spec = spec_of(t)
    for name, change, match in [
        ("extra", lambda s: s.update({"extra.w": ("F32", (1,))}), "missing \\['extra.w'\\]"),
        ("missing", lambda s: s.pop("mask"), "unexpected \\['mask'\\]"),
        ("shape", lambda s: s.update({"backbone.conv.weight": (torch.float32, (4, 3, 3))}), "expected F32\\[4, 3, 3\\]"),
        ("dtype", lambda s: s.update({"head.bias": (torch.float32, (5,))}), "is BF16\\[5\\], expected F32"),
    ]:
        s = dict(spec)
        change(s)
        with pytest.raises(Rejected, match=match):
            open_message(p, c1_key.public_key(), _expect(), spec=s)


def test_files_not_written_by_modfl_are_rejected(tmp_path, c1_key):
    """A correctly signed message re-serialised by another writer, and a plain safetensors file: both refused."""
    data = pack("update", _tensors(), _fields(), c1_key)
    meta = peek_bytes(tmp_path, data)
    p = tmp_path / "other.safetensors"
    p.write_bytes(save(_tensors(), metadata=meta))               # same content, safetensors' own layout
    with pytest.raises(Rejected, match="canonical|offsets|metadata"):
        open_message(p, c1_key.public_key(), _expect())
    p.write_bytes(save({"w": torch.zeros(2)}))
    with pytest.raises(Rejected, match="not a modfl drop message"):
        open_message(p, c1_key.public_key(), _expect())
    p.write_bytes(save({"w": torch.zeros(2)}, metadata=dict(meta, extra="1")))
    with pytest.raises(Rejected, match="unexpected \\['extra'\\]"):
        open_message(p, c1_key.public_key(), _expect())
    with pytest.raises(UserError, match="dtype"):
        pack("update", {"c": torch.zeros(2, dtype=torch.complex64)}, _fields(), c1_key)


def peek_bytes(tmp_path: Path, data: bytes) -> dict:
    p = tmp_path / "peek.safetensors"
    p.write_bytes(data)
    return peek(p)


def test_temporary_names_symlinks_and_vanished_files(tmp_path, c1_key):
    data = pack("update", _tensors(), _fields(), c1_key)
    final = tmp_path / "r0003-p1.update.safetensors"
    tmp = temp_path_for(final)
    tmp.write_bytes(data)                                        # complete, but still under its temporary name
    with pytest.raises(Incomplete, match="temporary"):
        open_message(tmp, c1_key.public_key(), _expect())
    with pytest.raises(Incomplete):
        open_message(final, c1_key.public_key(), _expect())     # not there yet
    assert list(scan(tmp_path)) == []
    outside = tmp_path.parent / f"{tmp_path.name}-outside.safetensors"
    outside.write_bytes(data)
    final.symlink_to(outside)
    with pytest.raises(Rejected, match="symbolic link"):
        open_message(final, c1_key.public_key(), _expect())
    assert list(scan(tmp_path)) == []
    fifo = tmp_path / "r0003-p2.update.safetensors"
    os.mkfifo(fifo)                                              # must not block the reader
    with pytest.raises(Rejected, match="not a regular file"):
        open_message(fifo, c1_key.public_key(), _expect())
    assert list(scan(tmp_path)) == []
    with pytest.raises(ValueError, match="temporary"):
        publish(tmp_path / ".hidden.safetensors", data)


def test_a_reader_never_sees_a_partial_file_under_the_final_name(tmp_path, c1_key):
    big = {"w": torch.randn(256, 1024)}                          # 1 MiB per publish
    versions = [pack("update", big, _fields(round=3, base=f"{i:064x}"), c1_key) for i in range(6)]
    final = tmp_path / "u.safetensors"
    seen, errors, done = set(), [], threading.Event()

    def reader():
        while not done.is_set():
            try:
                m = open_message(final, c1_key.public_key(), _expect(base=None))
                seen.add(m.base)
            except Incomplete as e:
                if "not there" not in str(e):
                    errors.append(str(e))
            except Rejected as e:
                errors.append(str(e))

    th = threading.Thread(target=reader)
    th.start()
    try:
        for _ in range(5):
            for v in versions:
                publish(final, v)
    finally:
        done.set()
        th.join()
    assert errors == []
    assert seen                                                  # the reader did read published files


def test_publish_killed_mid_write_leaves_only_a_temporary_file(tmp_path, c1_key):
    """SIGKILL while the data is being fsynced: the final name never appears, readers skip the leftover."""
    data = pack("update", _tensors(), _fields(), c1_key)
    drop = tmp_path / "drop"
    drop.mkdir()
    src, final, ready = tmp_path / "msg.bin", drop / "r0003-p1.update.safetensors", tmp_path / "ready"
    src.write_bytes(data)
    (drop / "other.safetensors").write_bytes(b"x")
    code = textwrap.dedent(f"""
        import os, time
        from pathlib import Path
        from modfl.transports.filedrop import publish
        def stuck(fd):
            Path({str(ready)!r}).write_text("x")
            time.sleep(60)
        os.fsync = stuck
        publish(Path({str(final)!r}), Path({str(src)!r}).read_bytes())
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], env=dict(os.environ, OMP_NUM_THREADS="1"))
    try:
        for _ in range(600):
            if ready.exists() or proc.poll() is not None:
                break
            threading.Event().wait(0.05)
        assert ready.exists(), "the publisher never reached fsync"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not final.exists()
    leftovers = [p.name for p in drop.iterdir() if p.name.startswith(".")]
    assert len(leftovers) == 1 and leftovers[0].endswith(".tmp")
    assert [p.name for p in scan(drop)] == ["other.safetensors"]      # the temp file is invisible to listings
    with pytest.raises(Incomplete):
        open_message(drop / leftovers[0], c1_key.public_key(), _expect())
    publish(final, data)                                         # a re-run publishes normally
    assert open_message(final, c1_key.public_key(), _expect()).round == 3


# -- ids and paths ------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("cid", ["c1", "robot-01", "a", "0", "x_y-z", "a" * 32])
def test_safe_client_ids(cid):
    assert check_client_id(cid) == cid


@pytest.mark.parametrize("cid", ["", "..", "../x", "a/b", "/abs", ".hidden", "-x", "_x", "Robot", "a b", "a" * 33,
                                 "server", "caf\u00e9", "c1\n", "c1\x00", 7, None])
def test_unsafe_client_ids_are_refused_in_one_line(tmp_path, cid):
    with pytest.raises(UserError) as ei:
        check_client_id(cid)
    _one_line(ei.value)
    with pytest.raises(UserError):
        DropLayout(tmp_path).update_path(cid, 0, 0)


def test_layout_paths_stay_inside_the_drop(tmp_path):
    lay = DropLayout(tmp_path / "drop")
    lay.create(["c1", "c2"])
    assert lay.update_path("c1", 3, 1) == tmp_path / "drop/clients/c1/outbox/r0003-p1.update.safetensors"
    assert lay.client_work_path("c2", 0, 0) == tmp_path / "drop/clients/c2/inbox/r0000-p0.work.safetensors"
    assert lay.work_path(12, 2) == tmp_path / "drop/rounds/r0012/p2/work.safetensors"
    assert lay.broadcast_path(12, 2) == tmp_path / "drop/rounds/r0012/p2/broadcast.safetensors"
    assert lay.listed_clients() == ["c1", "c2"]
    (lay.clients_dir / "Bad Name").mkdir()
    assert lay.listed_clients() == ["c1", "c2"]
    with pytest.raises(ValueError):
        lay.work_path(-1, 0)
    assert lay.inside(lay.update_path("c1", 0, 0)) == lay.update_path("c1", 0, 0)
    for bad in ("../x", "clients/../../x", "/etc/passwd"):
        with pytest.raises(UserError) as ei:
            resolve(lay.root, bad)
        _one_line(ei.value)
    with pytest.raises(UserError, match="outside the drop"):
        inside(lay.root, Path("/etc/passwd"))
    escape = lay.clients_dir / "c3"
    escape.symlink_to(tmp_path)                                  # a client folder that points out of the drop
    with pytest.raises(UserError, match="outside the drop"):
        lay.inside(lay.update_path("c3", 0, 0))
    assert lay.listed_clients() == ["c1", "c2"]                  # and is not listed as a client


def test_private_keys_are_saved_0600_atomically_and_load_back(tmp_path):
    k = generate_key()
    p = tmp_path / "state" / "server.key"
    save_private_key(p, k)
    assert stat.S_IMODE(p.stat().st_mode) == 0o600
    assert public_hex(load_private_key(p)) == public_hex(k)
    assert [q.name for q in p.parent.iterdir()] == ["server.key"]       # no temp file left
    with pytest.raises(UserError, match="refusing to overwrite"):
        save_private_key(p, generate_key())
    assert public_hex(load_private_key(p)) == public_hex(k)


def test_private_key_errors_are_one_line(tmp_path):
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey

    cases = {"missing": None, "garbled": b"-----BEGIN PRIVATE KEY-----\nnope\n-----END PRIVATE KEY-----\n",
             "binary": os.urandom(64),
             "x25519": X25519PrivateKey.generate().private_bytes(
                 serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())}
    for name, content in cases.items():
        p = tmp_path / f"{name}.key"
        if content is not None:
            p.write_bytes(content)
        with pytest.raises(UserError) as ei:
            load_private_key(p)
        _one_line(ei.value)
        assert str(p) in str(ei.value)
        assert {"missing": "not found", "garbled": "not a PEM", "binary": "not a PEM",
                "x25519": "not Ed25519"}[name] in str(ei.value)


def test_public_keys_as_hex_and_fingerprints():
    k = generate_key()
    h = public_hex(k)
    assert len(h) == 64 and h == h.lower() and public_hex(public_from_hex(h)) == h
    fp = fingerprint(k)
    assert len(fp) == 19 and fp.count("-") == 3 and fp == fingerprint(k.public_key())
    for bad in (h.upper(), h[:-1], h + "0", "zz" * 32, 5):
        with pytest.raises(UserError) as ei:
            public_from_hex(bad)
        _one_line(ei.value)


# -- enrolment ------------------------------------------------------------------------------------------------------------
def test_enrolment_bundle_and_server_record_end_to_end(tmp_path):
    drop, state, robots = tmp_path / "drop", tmp_path / "state", tmp_path / "robots"
    DropLayout(drop).create()
    st = init_server_state(state, FED, drop=drop)
    assert stat.S_IMODE((state / "server.key").stat().st_mode) == 0o600
    b1 = enroll(state, "c1", 40, robots / "c1", drop=drop)
    enroll(state, "c2", 25, robots / "c2", drop=drop)
    assert stat.S_IMODE((robots / "c1" / "client.key").stat().st_mode) == 0o600
    bundle = read_bundle(robots / "c1")
    assert (bundle.federation, bundle.client, bundle.samples) == (FED, "c1", 40)
    assert public_hex(bundle.server_key) == public_hex(st.key) and public_hex(bundle.key) == public_hex(b1.key)
    server = load_server_state(state)
    assert sorted(server.clients) == ["c1", "c2"] and server.clients["c2"].samples == 25
    # the robot signs with its bundle key; the server verifies with the enrolled key, and caps the sample count
    lay = DropLayout(drop)
    upd = lay.update_path("c1", 0, 0)
    publish(upd, pack("update", {"w": torch.ones(2)}, dict(federation=FED, round=0, phase=0, sender="c1",
                                                          base="00" * 32, body={"samples": 40}), bundle.key))
    msg = open_message(upd, server.client_key("c1"),
                       dict(federation=server.federation, kind="update", sender="c1", round=0, phase=0, base="00" * 32))
    assert server.check_samples("c1", msg.body["samples"]) == 40
    for claim in (41, 0, -3, 2.5, "40", True):
        with pytest.raises(Rejected):
            server.check_samples("c1", claim)
    with pytest.raises(Rejected, match="not enrolled"):
        server.client_key("c9")
    with pytest.raises(Rejected, match="not enrolled"):
        server.check_samples("c9", 1)
    # no private key in the drop
    assert not any(p.name.endswith(".key") for p in drop.rglob("*"))


def test_enrolment_refusals_are_one_line(tmp_path):
    drop, state = tmp_path / "drop", tmp_path / "state"
    drop.mkdir()
    with pytest.raises(UserError, match="inside the drop"):
        init_server_state(drop / "state", FED, drop=drop)
    init_server_state(state, FED, drop=drop)
    errors = []
    for call in (
        lambda: init_server_state(state, FED),                                   # would orphan the robots
        lambda: enroll(state, "c1", 10, drop / "b", drop=drop),                 # private key into the drop
        lambda: enroll(state, "Bad/Id", 10, tmp_path / "b1"),
        lambda: enroll(state, "c1", 0, tmp_path / "b2"),
        lambda: load_server_state(tmp_path / "nowhere"),
        lambda: read_bundle(tmp_path / "nowhere"),
    ):
        with pytest.raises(UserError) as ei:
            call()
        errors.append(str(ei.value))
    enroll(state, "c1", 10, tmp_path / "b3")
    with pytest.raises(UserError, match="already enrolled") as ei:
        enroll(state, "c1", 10, tmp_path / "b4")
    errors.append(str(ei.value))
    with pytest.raises(UserError, match="already exists"):
        enroll(state, "c2", 10, tmp_path / "b3")
    assert all("\n" not in e for e in errors)
    # re-keying replaces the key: the old bundle no longer verifies
    old = read_bundle(tmp_path / "b3")
    enroll(state, "c1", 12, tmp_path / "b5", replace=True)
    srv = load_server_state(state)
    assert public_hex(srv.client_key("c1")) != public_hex(old.key) and srv.clients["c1"].samples == 12


def test_damaged_bundles_are_refused_in_one_line(tmp_path):
    state = tmp_path / "state"
    init_server_state(state, FED)
    enroll(state, "c1", 10, tmp_path / "b1")
    enroll(state, "c2", 10, tmp_path / "b2")
    (tmp_path / "b1" / "client.key").write_bytes((tmp_path / "b2" / "client.key").read_bytes())
    with pytest.raises(UserError, match="does not belong") as ei:
        read_bundle(tmp_path / "b1")
    _one_line(ei.value)
    (tmp_path / "b2" / "bundle.json").write_text("{not json")
    with pytest.raises(UserError, match="garbled") as ei:
        read_bundle(tmp_path / "b2")
    _one_line(ei.value)
    (tmp_path / "state" / "enrolment.json").write_text('{"federation": "fed-test"}')
    with pytest.raises(UserError, match="garbled|server key") as ei:
        load_server_state(state)
    _one_line(ei.value)


# -- quarantine ------------------------------------------------------------------------------------------------------------
def test_quarantine_moves_with_reason_never_overwrites_and_is_idempotent(tmp_path, c1_key):
    lay = DropLayout(tmp_path / "drop")
    lay.create(["c1"])
    upd = lay.update_path("c1", 3, 1)
    upd.write_bytes(b"first")
    q1 = quarantine(lay, upd, "bad signature:\nnot c1's key")
    assert q1 == lay.quarantine_dir / "clients__c1__outbox__r0003-p1.update.safetensors"
    assert not upd.exists() and q1.read_bytes() == b"first"
    rec = json.loads((lay.quarantine_dir / (q1.name + ".reason.json")).read_text())
    assert rec["file"] == "clients/c1/outbox/r0003-p1.update.safetensors"
    assert rec["reason"] == "bad signature: not c1's key" and rec["size"] == 5
    assert quarantine(lay, upd, "again") is None                 # vanished: nothing to do, nothing written
    upd.write_bytes(b"second")
    q2 = quarantine(lay, upd, "replayed")
    assert q2.name.endswith(".1") and q1.read_bytes() == b"first" and q2.read_bytes() == b"second"
    (lay.quarantine_dir / "dropped-by-hand.bin").write_bytes(b"?")
    (lay.quarantine_dir / "gone.reason.json").write_text(json.dumps({"file": "x", "reason": "r", "time": "t"}))
    entries = {e.name: e for e in list_quarantine(lay)}
    assert entries[q1.name].reason.startswith("bad signature") and entries[q1.name].present
    assert entries[q2.name].reason == "replayed"
    assert entries["dropped-by-hand.bin"].reason == "(no reason record)"
    assert entries["gone"].present is False
    assert len(entries) == 4
    assert list_quarantine(tmp_path / "no-drop") == []
    secret = tmp_path / "outside-secret.txt"
    secret.write_text("keep")
    link = lay.outbox("c1") / "r0004-p0.update.safetensors"
    link.symlink_to(secret)
    q3 = quarantine(lay, link, "symbolic link")
    assert q3.is_symlink() and not os.path.lexists(link) and secret.read_text() == "keep"


# -- availability (issue 28, items 1-3) ------------------------------------------------------------------------------------
def _bomb_header(depth: int = 1100) -> bytes:
    """The issue's file: a safetensors header `{"__metadata__":` + 1,100 nested `[` ... `]` + `}` (~2 KB)."""
    raw = b'{"__metadata__":' + b"[" * depth + b"]" * depth + b"}"
    raw += b" " * (-(8 + len(raw)) % 8)
    return len(raw).to_bytes(8, "little") + raw


def test_deeply_nested_headers_are_rejected_before_parsing(tmp_path, c1_key):
    """Issue 28 item 1: json.loads raised RecursionError (a crash, not a reason) on this header."""
    p = tmp_path / "r0003-p1.update.safetensors"
    p.write_bytes(_bomb_header())
    for read in (lambda: open_message(p, c1_key.public_key(), _expect()), lambda: peek(p)):
        tracemalloc.start()
        try:
            with pytest.raises(Rejected, match="nests deeper than 3 levels") as ei:
                read()
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        _one_line(ei.value)
        assert peak < 1 << 20, peak
    # every depth a bomb may take, and the brackets hidden in strings that are not nesting at all
    from modfl.transports.filedrop.message import MAX_HEADER_DEPTH, nesting_within
    assert nesting_within(b'{"a":{"b":[1,2]},"c":"[[[[{{{{"}', MAX_HEADER_DEPTH) is True
    assert nesting_within(b'{"a":{"b":[[1]]}}', MAX_HEADER_DEPTH) is False
    assert nesting_within(b'{"a":"\\"[[[[\\\\"}', MAX_HEADER_DEPTH) is True
    assert nesting_within(b'{"a":[}', MAX_HEADER_DEPTH) is None and nesting_within(b'{"a', 3) is None
    for depth in (4, 50, 1_000_000):
        p.write_bytes(_bomb_header(depth))
        with pytest.raises(Rejected, match="nests deeper"):
            peek(p)


def test_metadata_must_be_a_flat_map_of_strings_before_parsing(tmp_path, c1_key):
    p = tmp_path / "u.safetensors"
    for meta in (b'{"a":["b"]}', b'{"a":{"b":"c"}}', b'{"a":1}', b'"x"', b'[]'):
        raw = b'{"__metadata__":' + meta + b"}"
        p.write_bytes(len(raw).to_bytes(8, "little") + raw)
        with pytest.raises(Rejected, match="not a flat map of strings to strings"):
            peek(p)
    raw = b'{"__metadata__":{"a":"b","c":"d\\"}"}}'
    p.write_bytes(len(raw).to_bytes(8, "little") + raw)
    with pytest.raises(Rejected, match="metadata fields wrong"):     # flat: parsed, then refused for its fields
        peek(p)


def test_a_signed_body_nested_too_deep_is_a_reason_not_a_crash(tmp_path, c1_key):
    """An enrolled client signs whatever body it likes; the server parses it after the signature verifies."""
    deep = '{"a":' * 1100 + "1" + "}" * 1100
    data = _resigned(pack("update", _tensors(), _fields(), c1_key), c1_key, body=deep)
    p = tmp_path / "u.safetensors"
    p.write_bytes(data)
    with pytest.raises(Rejected, match="nests deeper than 32 levels"):
        open_message(p, c1_key.public_key(), _expect())
    from modfl.transports.filedrop.message import body_of
    with pytest.raises(Rejected, match="nests deeper"):
        body_of(peek(p))                                  # what modfl drop status reads, unverified


def test_a_hostile_reason_record_does_not_stop_the_listing(tmp_path):
    lay = DropLayout(tmp_path / "drop")
    lay.create()
    (lay.quarantine_dir / "x.reason.json").write_text("[" * 100_000 + "]" * 100_000)
    (lay.quarantine_dir / "y.reason.json").write_text(json.dumps({"reason": "r" * 200_000}))
    got = {e.name: e.reason for e in list_quarantine(lay)}
    assert got == {"x": "(reason record unreadable)", "y": "(reason record unreadable)"}


def test_non_finite_and_unaveragable_tensors_are_found_by_name():
    from modfl.transports.filedrop.message import non_finite, too_large_to_average
    t = _tensors()
    assert non_finite(t) is None and too_large_to_average(t) is None
    t["head.bias"][1] = float("nan")
    assert non_finite(t) == "head.bias"
    big = {"a": torch.full((100,), 1e17), "w": torch.full((100, 100), 1e18), "x": torch.full((2,), 3e38)}
    assert non_finite(big) is None and too_large_to_average(big) == "w"     # 1e4 * 1e36 > float32 max / 4
    assert too_large_to_average({"a": big["a"], "i": torch.tensor([2 ** 62])}) is None
    assert too_large_to_average({"h": torch.full((3,), 60000.0, dtype=torch.float16)}) is None


def test_the_quarantine_is_trimmed_oldest_first_to_its_limits(tmp_path):
    from modfl.transports.filedrop.quarantine import QuarantineLimits, trim_quarantine
    lay = DropLayout(tmp_path / "drop")
    lay.create(["c1"])
    names = []
    for i in range(5):
        f = lay.outbox("c1") / f"junk{i}.bin"
        f.write_bytes(b"x" * 100 * (i + 1))
        names.append(quarantine(lay, f, f"junk {i}").name)
    removed = trim_quarantine(lay, QuarantineLimits(max_files=3, max_bytes=10_000))
    assert [e.name for e, _ in removed] == names[:2] and [n for _, n in removed] == [100, 200]
    assert [e.name for e in list_quarantine(lay)] == names[2:]
    removed = trim_quarantine(lay, QuarantineLimits(max_files=3, max_bytes=900))     # 300 + 400 + 500 bytes held
    assert [e.name for e, _ in removed] == names[2:3]
    assert sorted(os.listdir(lay.quarantine_dir)) == sorted(n + s for n in names[3:] for s in ("", ".reason.json"))
    assert trim_quarantine(lay, QuarantineLimits()) == []


def test_the_same_bytes_at_the_same_place_are_not_quarantined_twice(tmp_path):
    from modfl.transports.filedrop.quarantine import QuarantineBook, QuarantineLimits
    lay = DropLayout(tmp_path / "drop")
    lay.create(["c1", "c2"])
    logs: list[str] = []
    book = QuarantineBook(tmp_path / "state", lay, QuarantineLimits(max_files=2), logs.append)
    upd = lay.update_path("c1", 0, 0)
    upd.write_bytes(b"refused bytes")
    assert book.known(upd) is None and book.put(upd, "non-finite values") is not None
    upd.write_bytes(b"refused bytes")                          # the robot publishes its kept copy again
    assert book.known(upd)["reason"] == "non-finite values"
    assert book.known(upd) is not None and len(logs) == 1 and "left in place, not quarantined again" in logs[0]
    other = lay.update_path("c2", 0, 0)                      # the same bytes elsewhere are another matter
    other.write_bytes(b"refused bytes")
    assert book.known(other) is None
    upd.write_bytes(b"other bytes")                            # and other bytes at that place too
    assert book.known(upd) is None
    # remembered by the server's state, across restarts; the limits too
    again = QuarantineBook(tmp_path / "state", lay)
    upd.write_bytes(b"refused bytes")
    assert again.known(upd, note=False) is not None and again.limits.max_files == 2
    for i in range(3):
        f = lay.outbox("c1") / f"junk{i}"
        f.write_bytes(b"j")
        again.put(f, "junk")
    assert len(list_quarantine(lay)) == 2
    line = QuarantineBook(tmp_path / "state", lay).status_line(list_quarantine(lay))
    assert "limits 2 files" in line and "2 oldest removed" in line and "1 repeat(s)" in line, line


def test_backoff_doubles_up_to_its_cap_and_says_each_retry():
    import errno
    from modfl.transports.filedrop.faults import Backoff, transient_os_error
    logs, slept, now = [], [], [0.0]
    b = Backoff(logs.append, first_s=1, cap_s=5, sleep=slept.append, clock=lambda: now[0])
    e = OSError(errno.ENOSPC, "No space left on device", "/drop/x")
    for _ in range(5):
        b.wait(e, "writing")
    assert slept == [1, 2, 4, 5, 5] and len(logs) == 5
    assert logs[0] == "writing: /drop/x: No space left on device; retrying in 1 s (retry 1; nothing saved is lost)"
    now[0] = 100.0                                         # long after: starts again from the first wait
    b.wait(e, "writing")
    assert slept[-1] == 1
    assert transient_os_error(e) is e and transient_os_error(OSError(errno.ENOTDIR, "x")) is None
    wrapped = UserError("cannot write")
    wrapped.__cause__ = OSError(errno.EROFS, "Read-only file system")
    assert transient_os_error(wrapped) is wrapped.__cause__ and transient_os_error(ValueError()) is None


def test_a_watching_client_waits_out_transient_errors_and_stops_on_others(tmp_path, monkeypatch):
    import errno
    from modfl.transports.filedrop import client as cl
    from modfl.transports.filedrop.faults import Backoff
    calls, logs, slept = [], [], []
    results = [OSError(errno.ENOSPC, "No space left on device", "/robot/state"),
               OSError(errno.EROFS, "Read-only file system", "/drop/clients/c1/outbox"),
               {"trained": ["r0000-p0"], "applied": [], "skipped": []},
               OSError(errno.ENOTDIR, "Not a directory", "/drop")]

    def step(*a, **k):
        calls.append(1)
        r = results[len(calls) - 1]
        if isinstance(r, BaseException):
            raise r
        return r

    monkeypatch.setattr(cl, "client_step", step)
    with pytest.raises(NotADirectoryError):
        cl.watch(Path("b"), Path("d"), Path("s"), cl.ClientData(shard=(0, 1)), poll_s=7, log=logs.append,
                 backoff=Backoff(logs.append, sleep=slept.append))
    assert len(calls) == 4 and slept == [1, 2]                # one wait per retry; a step that worked: no wait
    assert [ln.split(": ", 1)[1] for ln in logs] == [
        "the step could not write: /robot/state: No space left on device; retrying in 1 s (retry 1; nothing saved "
        "is lost)",
        "the step could not write: /drop/clients/c1/outbox: Read-only file system; retrying in 2 s (retry 2; "
        "nothing saved is lost)"]
