"""S_m as the paper measures it (issue 11): trainable parameters only, float64-accurate, degenerate modules ranked last.

Every check is against an independent numpy float64 reference: per client the cosine between the weighted mean update
and that client's update (0 for a zero update), summed, divided by n.
"""

import json
import math

import numpy as np
import pytest
import torch
from torch import nn

from modfl.core import aggregator as aggregator_mod
from modfl.core.accumulator import UpdateAccumulator, UpdateRejected
from modfl.core.numerics import dot64, sq_norms64
from modfl.core.params import resolve_params
from modfl.errors import ConfigError
from modfl.strategies.adaptive import PLUGIN as ADAPTIVE, Adaptive, top_zeta
from modfl.strategies.fedlama import spread_from_moments

from fedutil import toy_federation


def reference_similarity(updates, weights, modules):
    """numpy float64: G = sum_c w_c dw_c / sum w; S_m = (1/n) sum_c cos(G, dw_c); None where ||G|| = 0."""
    total = float(sum(weights))
    out = {}
    for mod, keys in modules.items():
        def flat(u):
            return np.concatenate([u[k].numpy().astype(np.float64).ravel() for k in keys])
        g = None
        for w, u in zip(weights, updates):
            g = (w / total) * flat(u) if g is None else g + (w / total) * flat(u)
        gn = math.sqrt(float(np.dot(g, g)))
        if gn == 0.0:
            out[mod] = None
            continue
        cos = []
        for u in updates:
            f = flat(u)
            fn = math.sqrt(float(np.dot(f, f)))
            cos.append(float(np.dot(g, f)) / (gn * fn) if fn > 0 else 0.0)
        out[mod] = sum(cos) / len(cos)
    return out


def aggregate(modules, updates, weights, **kw):
    template = {k: v for k, v in updates[0].items()}
    acc = UpdateAccumulator(modules, template, **kw)
    for c, (u, w) in enumerate(zip(updates, weights)):
        acc.add(c, w, u)
    return acc.finalize()


# -- precision ---------------------------------------------------------------------------------------------------------------
def test_numerics_match_float64_on_mixed_shapes():
    g = torch.Generator().manual_seed(3)
    shapes = [(3,), (64,), (1023,), (1024,), (5000,), (16 * 1024,), (16 * 1024 + 7,), (300, 700), (2, 3, 4, 5)]
    ts = [torch.randn(s, generator=g) + 0.4 for s in shapes] + [torch.randn(4096, generator=g).half()]
    # the row path off the fast float32 one: float64, half precision, and a non-contiguous (transposed) tensor
    ts += [torch.randn(40_000, generator=g).double(), torch.randn(40_000, generator=g).half(),
           torch.randn(300, 700, generator=g).t()]
    # a contiguous view at an offset into a larger storage (as an unflattened state dict holds them)
    ts += [torch.randn(150_001, generator=g)[70_001:].view(400, 200)]
    got = sq_norms64(ts)
    for t, v in zip(ts, got):
        x = t.double().numpy().ravel()
        assert v == pytest.approx(float(np.dot(x, x)), rel=1e-7)
    a, b = torch.randn(200_003, generator=g) + 0.2, torch.randn(200_003, generator=g) + 0.2
    want = float(np.dot(a.double().numpy(), b.double().numpy()))
    assert dot64(a, b) == pytest.approx(want, rel=1e-7)
    # the norm pass is also the finiteness check
    assert not math.isfinite(sq_norms64([torch.tensor([1.0, float("nan")])])[0])
    row_nan = torch.zeros(100_000)
    row_nan[77_777] = float("nan")
    assert not math.isfinite(sq_norms64([row_nan])[0])
    f32max = float(torch.finfo(torch.float32).max)
    for n in (20, 20_000, 200_000):                  # float64 path and row path: squares beyond float32 show
        assert not sq_norms64([torch.full((n,), 1e20)])[0] <= f32max


def test_rejects_values_whose_squares_overflow_float32():
    acc = UpdateAccumulator({"m": ["w"]}, {"w": torch.zeros(8)})
    with pytest.raises(UpdateRejected, match="too large"):
        acc.add(0, 1, {"w": torch.full((8,), 1e20)})   # squares 1e40 overflow float32 (small tensor, float64 path)
    big = UpdateAccumulator({"m": ["w"]}, {"w": torch.zeros(100_000)})
    with pytest.raises(UpdateRejected, match="too large"):
        big.add(0, 1, {"w": torch.full((100_000,), 1e20)})   # row path: the float32 row sums of squares overflow


def test_similarity_agrees_to_1e_7_on_3m_element_modules():
    # the `paper` preset's backbone is ~3 M elements; two modules of that size, one split over two tensors
    g = torch.Generator().manual_seed(11)
    shapes = {"a.w": (2_500_000,), "a.b": (691_658,), "b.w": (3_000_000,)}
    modules = {"a": ["a.w", "a.b"], "b": ["b.w"]}
    common = {k: torch.randn(s, generator=g) + 0.05 for k, s in shapes.items()}
    agree = {"a": 1.0, "b": 0.25}           # S_a ~ 0.7, S_b ~ 0.25: a well-agreeing and a poorly agreeing module
    updates, weights = [], [40, 7, 13, 25, 31, 9]
    for c in range(len(weights)):
        u = {}
        for m, ks in modules.items():
            for k in ks:
                u[k] = (agree[m] * common[k] + torch.randn(shapes[k], generator=g)) * (0.5 + 0.1 * c)
        updates.append(u)
    res = aggregate(modules, updates, weights)
    ref = reference_similarity(updates, weights, modules)
    for m in modules:
        assert 0.1 < ref[m] < 0.9
        assert abs(res.similarity[m] - ref[m]) <= 1e-7 * abs(ref[m]), (m, res.similarity[m], ref[m])


def test_many_small_tensors_agree_with_float64_and_keep_their_own_storage():
    # a state-dict-like layout: small keys (folded as one flat vector) between big ones, in several modules, with
    # buffers left out of S_m in the middle of a module, an empty tensor, a float64 key and more clients than one block
    g = torch.Generator().manual_seed(5)
    shapes = {"a.conv": (64, 3, 3), "a.bn.w": (64,), "a.bn.mean": (64,), "a.big": (300, 200), "a.empty": (0,),
              "a.bias": (200,), "b.w": (40_000,), "b.bias": (7,), "c.bn.mean": (16,), "c.w": (16, 16)}
    dtypes = {"a.bias": torch.float64}
    modules = {"a": ["a.conv", "a.bn.w", "a.bn.mean", "a.big", "a.empty", "a.bias"], "b": ["b.w", "b.bias"],
               "c": ["c.bn.mean", "c.w"]}
    params = [k for k in shapes if "mean" not in k]
    common = {k: torch.randn(s, generator=g, dtype=dtypes.get(k, torch.float32)) for k, s in shapes.items()}
    weights = [3, 9, 4, 12, 8, 1, 6, 2, 5, 7, 10]
    updates = [{k: 0.8 * common[k] + torch.randn(s, generator=g, dtype=common[k].dtype) for k, s in shapes.items()}
               for _ in weights]
    res = aggregate(modules, updates, weights, similarity_keys=params)
    ref = reference_similarity(updates, weights, {m: [k for k in ks if k in params] for m, ks in modules.items()})
    for m in modules:
        # 3e-8, not 1e-8: A and U are float32 sums, which round at ~2e-8 on a few thousand elements (the key-by-key
        # fold before the flat layout gave the same 1.9e-8 on module a)
        assert abs(res.similarity[m] - ref[m]) <= 3e-8 * abs(ref[m]), (m, res.similarity[m], ref[m])
    total = sum(weights)
    for k in shapes:
        want = sum(w * u[k].double() for w, u in zip(weights, updates)) / total
        assert res.update[k].dtype == common[k].dtype and res.update[k].shape == shapes[k]
        assert torch.allclose(res.update[k].double(), want, rtol=0, atol=1e-5), k
    ptrs = [t.untyped_storage().data_ptr() for t in res.update.values() if t.numel()]
    assert len(set(ptrs)) == len(ptrs), "results share storage (safetensors refuses to save those)"


def test_fedlama_spread_at_relative_spread_1e_4():
    # clients agree closely: sum_c p_c ||dw_c - G||^2 is 1e-4 of ||G||^2 on a 1 M-element layer; the moment form
    # sum_c p_c ||dw_c||^2 - ||G||^2 cancels four digits, which float32 norms could not afford (26 % error before)
    g = torch.Generator().manual_seed(5)
    n_el = 1_000_000
    base = torch.randn(n_el, generator=g) + 0.1
    updates = [{"w": base + 1e-2 * torch.randn(n_el, generator=g)} for _ in range(8)]
    for weighting, samples in (("uniform", [1] * 8), ("samples", [3, 9, 4, 7, 1, 5, 8, 2])):
        res = aggregate({"m": ["w"]}, updates, samples, similarity=False, weighting=weighting)
        p = np.array(samples if weighting == "samples" else [1] * 8, dtype=np.float64)
        p /= p.sum()
        xs = [u["w"].double().numpy() for u in updates]
        mean = sum(pc * x for pc, x in zip(p, xs))
        want = float(sum(pc * np.dot(x - mean, x - mean) for pc, x in zip(p, xs)))
        assert 5e-5 < want / float(np.dot(mean, mean)) < 2e-4        # the case the issue names
        got = spread_from_moments(res.key_sq_norm_weighted["w"], [res.update["w"]])
        assert got == pytest.approx(want, rel=1e-4), weighting


# -- what S_m covers ---------------------------------------------------------------------------------------------------------
class ThreeBN(nn.Module):
    """Three modules of Linear + BatchNorm: each has weights and running statistics."""

    def __init__(self):
        super().__init__()
        self.a = nn.Sequential(nn.Linear(8, 8), nn.BatchNorm1d(8))
        self.b = nn.Sequential(nn.Linear(8, 8), nn.BatchNorm1d(8))
        self.c = nn.Sequential(nn.Linear(8, 8), nn.BatchNorm1d(8))


def test_buffers_would_change_the_top_zeta_set():
    model = ThreeBN()
    state = {k: v for k, v in model.state_dict().items() if v.is_floating_point()}
    modules = {m: [k for k in state if k.startswith(m + ".")] for m in ("a", "b", "c")}
    params = {n for n, _ in model.named_parameters()}
    g = torch.Generator().manual_seed(2)
    common = {k: torch.randn(v.shape, generator=g) for k, v in state.items()}
    agree = {"a": 3.0, "b": 1.0, "c": 0.3}          # on the weights: a > b > c
    updates, weights = [], [5, 3, 8, 2, 6]
    for c in range(len(weights)):
        u = {}
        for k, v in state.items():
            m = k.split(".")[0]
            if k in params:
                u[k] = agree[m] * common[k] + torch.randn(v.shape, generator=g)
            elif m == "c":
                # running statistics move far and alike on every client (the same data statistics)
                u[k] = 20.0 * common[k].abs() + 0.01 * torch.randn(v.shape, generator=g)
            else:
                u[k] = 0.1 * torch.randn(v.shape, generator=g)
        updates.append(u)
    order = ("a", "b", "c")
    res = aggregate(modules, updates, weights, similarity_keys=params)
    ref = reference_similarity(updates, weights, {m: [k for k in ks if k in params] for m, ks in modules.items()})
    with_buffers = aggregate(modules, updates, weights)                  # similarity_keys=None: every tensor
    ref_buffers = reference_similarity(updates, weights, modules)
    for m in order:
        assert res.similarity[m] == pytest.approx(ref[m], rel=1e-6)
        assert with_buffers.similarity[m] == pytest.approx(ref_buffers[m], rel=1e-6)
    assert top_zeta(res.similarity, order, 2) == ("a", "b")
    assert top_zeta(with_buffers.similarity, order, 2) == ("a", "c")    # the buffers swamp module c's weights
    # the mean covers every travelling tensor either way
    for k in state:
        assert torch.equal(res.update[k], with_buffers.update[k])


class _Recording(UpdateAccumulator):
    """The federation's accumulator, keeping a copy of what it was given (for the reference)."""
    log: list = []

    def __init__(self, modules, template, **kw):
        super().__init__(modules, template, **kw)
        self.rec = {"modules": {m: list(ks) for m, ks in modules.items()}, "kw": kw, "updates": [], "weights": []}
        _Recording.log.append(self.rec)

    def add(self, client_id, num_samples, update):
        self.rec["updates"].append({k: v.clone() for k, v in update.items()})
        self.rec["weights"].append(num_samples)
        super().add(client_id, num_samples, update)


@pytest.mark.parametrize("buffers", [False, True])
def test_federation_measures_trainable_parameters_unless_asked(monkeypatch, buffers):
    _Recording.log = []
    # the default rule (core/aggregator.py: the mean) builds the accumulator of every phase
    monkeypatch.setattr(aggregator_mod, "UpdateAccumulator", _Recording)
    extra = {"zeta": 2, "similarity_buffers": True} if buffers else {"zeta": 2}
    asm = toy_federation("adaptive", clients=3, rounds=2, extra=extra)
    fed = asm.federation
    fed.run()
    params = {n for n, _ in fed.model.named_parameters()}
    full = [ln for ln in fed.metrics_lines if ln.get("phase") == "full"]
    recs = [r for r in _Recording.log if r["kw"]["similarity"]]
    assert len(full) == len(recs) == 2
    moved_buffers = False
    for ln, rec in zip(full, recs):
        moved_buffers |= _matches_reference(ln["similarity"], rec, params, buffers)
        # bytes still count every travelling tensor, buffers included
        assert ln["bytes_up"] == 3 * fed.ctx.model_bytes
    assert moved_buffers
    assert asm.strategy.similarity_buffers is buffers


def _matches_reference(similarity, rec, params, buffers) -> bool:
    """Assert a recorded aggregation's S_m equals the float64 reference over the keys the phase asked for (parameters
    only, or with buffers); True when the other choice would have given a different S_m (the toy encoder and context
    have BatchNorm statistics, so counting them matters)."""
    mods = rec["modules"]
    only_params = {m: [k for k in ks if k in params] for m, ks in mods.items()}
    want = reference_similarity(rec["updates"], rec["weights"], mods if buffers else only_params)
    other = reference_similarity(rec["updates"], rec["weights"], only_params if buffers else mods)
    for m in mods:
        assert similarity[m] == pytest.approx(want[m], rel=1e-6, abs=1e-9)
    return any(abs(want[m] - other[m]) > 1e-3 for m in ("encoder", "context"))


@pytest.mark.parametrize("buffers", [False, True])
def test_strategy_kit_driver_measures_what_the_federation_measures(monkeypatch, buffers):
    # the kit's driver used to take S_m over every key, BatchNorm statistics included, whatever the phase asked
    from modfl.testing import StrategyDriver, default_model
    from modfl.testing import driver as driver_mod

    class Recording(_Recording):
        def finalize(self):
            res = super().finalize()
            self.rec["similarity"] = res.similarity
            return res

    _Recording.log = []
    monkeypatch.setattr(driver_mod, "UpdateAccumulator", Recording)
    model = default_model()
    drv = StrategyDriver.for_model(model, num_clients=3, rounds=2)
    strategy = ADAPTIVE.factory(**resolve_params(ADAPTIVE.params, {"zeta": 2, "similarity_buffers": buffers},
                                                 "adaptive"))
    strategy.setup(drv.ctx)
    drv.run(strategy)
    params = {n for n, _ in model.named_parameters()}
    recs = [r for r in _Recording.log if r["kw"]["similarity"]]
    assert len(recs) == 2
    moved_buffers = False
    for rec in recs:
        moved_buffers |= _matches_reference(rec["similarity"], rec, params, buffers)
    assert moved_buffers


def test_similarity_buffers_is_a_declared_validated_parameter():
    assert resolve_params(ADAPTIVE.params, {}, "adaptive")["similarity_buffers"] is False
    assert resolve_params(ADAPTIVE.params, {"similarity_buffers": "true"}, "adaptive")["similarity_buffers"] is True
    with pytest.raises(ConfigError, match="--similarity-buffers must be bool"):
        resolve_params(ADAPTIVE.params, {"similarity_buffers": "maybe"}, "adaptive")
    assert Adaptive(zeta=1, similarity_buffers=True).params["similarity_buffers"] is True


# -- degenerate modules ----------------------------------------------------------------------------------------------------
def test_module_that_did_not_move_ranks_after_negative_similarity():
    # module "still": the clients' updates cancel (G = 0); module "against": S < 0 (one heavy client along G,
    # two light ones with large updates against it); module "with": S > 0
    still = [torch.tensor([0.0, 0.0]), torch.tensor([1.0, -2.0]), torch.tensor([-1.0, 2.0])]
    against = [torch.tensor([1.0, 0.0]), torch.tensor([-10.0, 5.0]), torch.tensor([-10.0, -5.0])]
    with_ = [torch.tensor([1.0, 1.0]), torch.tensor([1.0, 0.9]), torch.tensor([0.9, 1.0])]
    updates = [{"s": s, "a": a, "w": w} for s, a, w in zip(still, against, with_)]
    weights = [100, 1, 1]
    modules = {"still": ["s"], "against": ["a"], "with": ["w"]}
    res = aggregate(modules, updates, weights)
    ref = reference_similarity(updates, weights, modules)
    assert res.similarity["still"] is None and ref["still"] is None
    assert res.similarity["against"] == pytest.approx(ref["against"], rel=1e-6) and ref["against"] < 0
    assert res.similarity["with"] == pytest.approx(ref["with"], rel=1e-6) and ref["with"] > 0
    order = ("still", "against", "with")
    assert top_zeta(res.similarity, order, 1) == ("with",)
    assert top_zeta(res.similarity, order, 2) == ("against", "with")      # a module that moved against G beats one that did not move
    assert top_zeta(res.similarity, order, 3) == order
    # None is valid JSON (metrics.jsonl, strategy state) and survives the round trip
    assert json.loads(json.dumps(res.similarity))["still"] is None


def test_undefined_similarities_tie_in_module_order():
    order = ("m1", "m2", "m3", "m4", "m5")
    s = {"m1": None, "m2": -0.9, "m3": float("nan"), "m4": None, "m5": -0.1}
    assert top_zeta(s, order, 2) == ("m2", "m5")
    assert top_zeta(s, order, 3) == ("m1", "m2", "m5")                 # the earliest undefined one fills the set
    assert top_zeta(s, order, 4) == ("m1", "m2", "m3", "m5")
    assert top_zeta({m: None for m in order}, order, 2) == ("m1", "m2")


def test_module_without_parameters_has_undefined_similarity():
    # a module holding only floating-point buffers has nothing S_m could measure
    upd = [{"w": torch.tensor([1.0, 2.0]), "rm": torch.tensor([5.0])}, {"w": torch.tensor([2.0, 1.0]),
                                                                         "rm": torch.tensor([4.0])}]
    res = aggregate({"p": ["w"], "stats": ["rm"]}, upd, [1, 1], similarity_keys={"w"})
    assert res.similarity["stats"] is None and res.similarity["p"] is not None
    assert res.update["rm"].item() == 4.5


# -- what users read ----------------------------------------------------------------------------------------------------------
def test_models_command_reports_parameters_buffers_and_bytes(modfl_bin):
    import subprocess
    r = subprocess.run([modfl_bin, "models", "toy", "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    enc = info["modules"][0]
    assert enc["module"] == "encoder"
    assert (enc["parameters"], enc["buffers"]) == (16 * 32 + 32 + 2 * 32, 2 * 32)
    assert enc["bytes"] == 4 * (enc["parameters"] + enc["buffers"])
    assert info["total"]["parameters"] == info["trainable_parameters"]
    r = subprocess.run([modfl_bin, "models", "toy"], capture_output=True, text=True)
    assert r.returncode == 0 and "buffers" in r.stdout and f"{enc['parameters']:,}" in r.stdout
