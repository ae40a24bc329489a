"""The built-in codecs against float64 numpy references, the message format and the exact byte count
(docs/architecture.md, "Codecs")."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from modfl.codecs.int8 import BLOCK, Int8
from modfl.codecs.topk import TopK, kept
from modfl.core.codec import CodecError, CodecMap, Codecs, check_layout, layout_bytes, payload_bytes
from modfl.core.codecspec import parse_codec, parse_codec_map
from modfl.core.coding import ClientCoding, KeySpace, ServerCoding, decode_message, encode_message


def _vec(n=3000, seed=0, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, generator=g) * scale
    x[::97] *= 40.0                       # outliers: blocks with very different scales
    x[1000:1300] = 0.0                    # a block of zeros (scale 0)
    return x


@pytest.mark.parametrize("spec", ["none", "fp16", "bf16", "int8", "int8:stochastic", "topk:0.01", "topk:0.3-ef",
                                  "int8+ef"])
@pytest.mark.parametrize("n", [1, 255, 256, 257, 3000])
def test_layout_is_exact_and_bytes_are_its_sum(spec, n):
    codec = parse_codec(spec)
    x = _vec(n)
    parts = codec.encode(x, torch.Generator().manual_seed(1))
    lay = codec.layout(n)
    assert {p: (tuple(t.shape), t.dtype) for p, t in parts.items()} == {p: (tuple(s), d) for p, (s, d) in lay.items()}
    assert payload_bytes(parts) == layout_bytes(lay)
    assert codec.decode(parts, n).shape == (n,)


def test_int8_nearest_against_float64_reference():
    x = _vec()
    codec = Int8()
    parts = codec.encode(x)
    xd = x.double().numpy()
    pad = np.pad(xd, (0, -len(xd) % BLOCK)).reshape(-1, BLOCK)
    s_ref = np.abs(pad).max(axis=1) / 127.0
    np.testing.assert_allclose(parts["scale"].double().numpy(), s_ref, rtol=2e-7, atol=0)
    q_ref = np.rint(np.divide(pad, s_ref[:, None], out=np.zeros_like(pad), where=s_ref[:, None] > 0))
    q_ref = q_ref.reshape(-1)[: len(xd)]
    diff = parts["q"].numpy().astype(np.int64) - q_ref.astype(np.int64)
    assert np.abs(diff).max() <= 1 and (diff != 0).mean() < 1e-3     # only float32 ties may round the other way
    xhat = codec.decode(parts, len(xd)).double().numpy()
    s_each = np.repeat(s_ref, BLOCK)[: len(xd)]
    assert np.all(np.abs(xhat - xd) <= 0.5 * s_each * (1 + 1e-5) + 1e-30)
    assert np.all(xhat[1024:1280] == 0.0)                            # the all-zero block decodes to zeros


def test_int8_stochastic_is_unbiased_and_within_one_step():
    x = _vec(512, seed=3)
    codec = Int8(stochastic=True)
    draws = 4000
    total = torch.zeros(512, dtype=torch.float64)
    s = codec.encode(x)["scale"].double().repeat_interleave(BLOCK)[:512]
    for i in range(draws):
        xhat = codec.decode(codec.encode(x, torch.Generator().manual_seed(i)), 512).double()
        assert bool(((xhat - x.double()).abs() < s * (1 + 1e-5) + 1e-30).all())
        total += xhat
    err = (total / draws - x.double()).abs()
    # Bernoulli rounding: the mean of N draws has std <= s / (2 sqrt N); 5 sigma
    assert bool((err <= 5 * s / (2 * math.sqrt(draws)) + 1e-12).all())


def test_int8_stochastic_is_a_function_of_its_seed():
    x = _vec(700)
    codec = Int8(stochastic=True)
    a = codec.encode(x, torch.Generator().manual_seed(5))
    b = codec.encode(x, torch.Generator().manual_seed(5))
    c = codec.encode(x, torch.Generator().manual_seed(6))
    assert torch.equal(a["q"], b["q"]) and not torch.equal(a["q"], c["q"])


def test_fp16_and_bf16_match_numpy_casts_and_say_when_lossless():
    x = _vec(1000, scale=0.01)
    fp16, bf16 = parse_codec("fp16"), parse_codec("bf16")
    assert np.array_equal(fp16.decode(fp16.encode(x), 1000).numpy(), x.numpy().astype(np.float16).astype(np.float32))
    rel = ((bf16.decode(bf16.encode(x), 1000) - x).abs() / x.abs().clamp_min(1e-30))
    assert float(rel.max()) <= 2.0 ** -8
    assert fp16.lossless_for(torch.float16) and not fp16.lossless_for(torch.float32)
    assert bf16.lossless_for(torch.bfloat16) and parse_codec("none").lossless_for(torch.float32)
    with pytest.raises(CodecError, match="outside"):
        fp16.encode(torch.tensor([1e6, 0.0]))


def test_topk_keeps_exactly_k_largest_entries():
    x = _vec(5000, seed=9)
    codec = TopK(0.01)
    k = kept(5000, 0.01)
    assert k == 50
    parts = codec.encode(x)
    assert parts["idx"].numel() == k and bool((parts["idx"][1:] > parts["idx"][:-1]).all())
    xhat = codec.decode(parts, 5000)
    assert int((xhat != 0).sum()) == k
    mags = np.abs(x.double().numpy())
    kept_set = set(parts["idx"].tolist())
    dropped = np.array([m for i, m in enumerate(mags) if i not in kept_set])
    assert mags[list(kept_set)].min() >= dropped.max()
    assert np.array_equal(xhat.numpy()[list(kept_set)], x.numpy()[list(kept_set)])


def test_topk_rejects_bad_indices():
    codec = TopK(0.5)
    with pytest.raises(CodecError, match="strictly increasing"):
        codec.decode({"idx": torch.tensor([3, 3], dtype=torch.int32), "val": torch.ones(2)}, 4)
    with pytest.raises(CodecError, match="inside"):
        codec.decode({"idx": torch.tensor([1, 9], dtype=torch.int32), "val": torch.ones(2)}, 4)


def _space():
    state = {"a.w": torch.zeros(40, 10), "a.b": torch.zeros(10), "b.w": torch.zeros(300), "c.w": torch.zeros(7)}
    km = {"a.w": "a", "a.b": "a", "b.w": "b", "c.w": "c"}
    return state, KeySpace(state, km)


def test_error_feedback_sum_of_sent_tracks_sum_of_true():
    state, space = _space()
    codecs = parse_codec_map("topk:0.02")
    residual: dict = {}
    g = torch.Generator().manual_seed(0)
    true_sum = {k: torch.zeros_like(v, dtype=torch.float64) for k, v in state.items()}
    sent_sum = {k: torch.zeros_like(v, dtype=torch.float64) for k, v in state.items()}
    gaps = []
    for t in range(200):
        upd = {k: torch.randn(v.shape, generator=g) * 0.1 + 0.05 for k, v in state.items()}
        _, decoded = encode_message(upd, list(state), space, codecs, (0, t), residual)
        for k in state:
            true_sum[k] += upd[k].double()
            sent_sum[k] += decoded[k].double()
            # sent + residual = true, exactly up to float32 rounding of the running residual
            assert torch.allclose(sent_sum[k] + residual[k].double(), true_sum[k], atol=1e-3)
        gaps.append(sum(float((true_sum[k] - sent_sum[k]).norm()) for k in state))
    total = sum(float(true_sum[k].norm()) for k in state)
    # the gap is the current residual: bounded, while the sums grow linearly - relative error goes to zero
    assert gaps[-1] / total < 0.2 and max(gaps[100:]) < 3 * max(gaps[:100])


def test_message_round_trip_with_key_headers_and_exact_layout_check():
    state, space = _space()
    codecs = parse_codec_map("int8,c=none,b=topk:0.1")
    upd = {k: torch.randn(v.shape) for k, v in state.items()}
    keys = ["a.w", "a.b", "b.w", "c.w"]
    msg, decoded = encode_message(upd, keys, space, codecs, (0, 1))
    assert "c.w" in msg and "@a/keys" in msg and msg["@a/keys"].tolist() == [0, 1]
    out, coded = decode_message(msg, keys, space, codecs, "client 0")
    assert coded == {"a.w", "a.b", "b.w"} and torch.equal(out["c.w"], upd["c.w"])
    for k in keys:
        assert torch.equal(out[k], decoded[k])
    assert payload_bytes(msg) == layout_bytes(space.layout(keys, codecs))
    bad = dict(msg)
    bad["@a/q"] = bad["@a/q"][:-1]
    with pytest.raises(CodecError, match="@a/q has shape"):
        decode_message(bad, keys, space, codecs, "client 0")
    with pytest.raises(CodecError, match="missing"):
        decode_message({k: v for k, v in msg.items() if k != "@b/idx"}, keys, space, codecs, "client 0")


def test_coded_downlink_keeps_server_and_clients_bitwise_equal():
    state, space = _space()
    down = parse_codec_map("int8:stochastic")
    server_state = {k: torch.randn(v.shape) for k, v in state.items()}
    codecs = Codecs(down=down)
    server = ServerCoding(codecs, space, server_state, run_seed=3, modules=("a", "b", "c"))
    clients = {c: ClientCoding(codecs, space, server_state, ("a", "b", "c")) for c in range(3)}
    local = {c: {k: torch.randn(v.shape) for k, v in state.items()} for c in range(3)}   # trained copies
    keys = list(state)
    msg = server.send(keys, [0, 1, 2], server_state, ("down", 0))
    assert not any(n.startswith("@") for n in msg)              # the first downlink carries values
    for step in range(6):
        for c in clients:
            clients[c].receive(msg, local[c])
            for k in keys:
                assert torch.equal(local[c][k], server_state[k])
        for k in keys:                                             # the server applies an aggregate
            server_state[k] += torch.randn(state[k].shape) * 0.01
        msg = server.send(keys, [0, 1, 2], server_state, ("down", step + 1))
        assert all(n.startswith("@") for n in msg)                 # every receiver holds the mirror: coded
    # a client that missed a downlink (2 here) is sent values again, and so is everyone in that message
    for k in keys:
        server_state[k] += 0.01
    msg = server.send(keys, [0, 1], server_state, ("down", 9))
    assert all(n.startswith("@") for n in msg)
    assert not any(n.startswith("@") for n in server.send(keys, [0, 2], server_state, ("down", 10)))


def test_spec_errors_are_one_line_and_name_the_fix():
    with pytest.raises(CodecError, match="topk:0.01"):
        parse_codec("topk")
    with pytest.raises(CodecError, match="unknown codec|known"):
        parse_codec("zip")
    with pytest.raises(CodecError, match="modules are a, b"):
        parse_codec_map("x=int8", ["a", "b"])
    with pytest.raises(CodecError, match="two default"):
        parse_codec_map("int8,fp16")
    assert parse_codec_map("a=int8", ["a", "b"]).spec() == "a=int8"
    assert parse_codec_map("topk:0.01").of("z").spec() == "topk:0.01"


@pytest.mark.parametrize("name,args", [("none", [None]), ("fp16", [None]), ("bf16", [None]),
                                       ("int8", [None, "stochastic"]), ("topk", ["0.01", "0.5", "1"])])
def test_builtin_codecs_pass_the_plugin_contract(name, args):
    from modfl.core import plugins
    from modfl.testing import check_codec_plugin
    check_codec_plugin(plugins.load("codecs", name), args)


def test_the_contract_check_finds_a_codec_that_lies_about_its_layout():
    from modfl.testing import ContractViolation, check_codec

    class Liar(Int8):
        def layout(self, numel):
            return {"q": ((numel,), torch.int8)}        # forgets its scales: the ledger would under-count
    with pytest.raises(ContractViolation, match="layout"):
        check_codec(Liar())

    class Noisy(Int8):
        def encode(self, x, generator=None):
            return super().encode(x + torch.randn(x.shape), generator)   # draws from the global RNG
    with pytest.raises(ContractViolation, match="same generator seed|farther"):
        check_codec(Noisy())


def test_one_module_partly_as_values_and_partly_coded():
    state, space = _space()
    codecs = Codecs(down=parse_codec_map("int8"))
    server_state = {k: torch.randn(v.shape) for k, v in state.items()}
    server = ServerCoding(codecs, space, server_state, run_seed=0, modules=("a", "b", "c"))
    client = ClientCoding(codecs, space, server_state, ("a", "b", "c"))
    local = {k: torch.zeros(v.shape) for k, v in state.items()}
    client.receive(server.send(["a.w"], [0], server_state, ("d", 0)), local)
    server_state["a.w"] += 0.5
    server_state["a.b"] += 0.5
    msg = server.send(["a.w", "a.b"], [0], server_state, ("d", 1))     # a.w held: coded; a.b never sent: values
    assert "a.b" in msg and msg["@a/keys"].tolist() == [0]
    client.receive(msg, local)
    for k in ("a.w", "a.b"):
        assert torch.equal(local[k], server_state[k])
