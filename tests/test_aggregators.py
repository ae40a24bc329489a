"""Aggregation rules against numpy references (docs/architecture.md, "Robust aggregation"): the mean is the
UpdateAccumulator bitwise, median / trimmed mean / multi-Krum / clipping match float64 numpy, with ties, n = 1 and
identical updates; NaN is refused before any rule; S_m and the moments are measured against the change applied."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from modfl.core import plugins
from modfl.core.accumulator import UpdateAccumulator, UpdateRejected
from modfl.core.aggregator import MEAN, AggregatorError, check_phase, parse_aggregator
from modfl.testing import check_aggregator_plugin

TEMPLATE = {"a.w": torch.zeros(40, 2048), "a.b": torch.zeros(7), "a.bn": torch.zeros(5), "b.w": torch.zeros(3, 4)}
MODULES = {"a": ["a.w", "a.b", "a.bn"], "b": ["b.w"]}
SIM_KEYS = ("a.w", "a.b", "b.w")
KEYS = ["a.w", "a.b", "a.bn", "b.w"]


def _updates(n, seed=0, ints=False):
    g = torch.Generator().manual_seed(seed)
    if ints:     # small integers: many exact ties per coordinate
        return [{k: torch.randint(-2, 3, v.shape, generator=g).float() for k, v in TEMPLATE.items()}
                for _ in range(n)]
    return [{k: torch.randn(v.shape, generator=g) * (1 + i) for k, v in TEMPLATE.items()} for i in range(n)]


def _aggregate(rule, updates, samples=None, weighting="samples", similarity=True):
    agg = parse_aggregator(rule) if isinstance(rule, str) else rule
    a = agg.start(MODULES, TEMPLATE, similarity=similarity, weighting=weighting, similarity_keys=SIM_KEYS,
                  clients=len(updates))
    for cid, u in enumerate(updates):
        a.add(cid, (samples or [1] * len(updates))[cid], u)
    return a.finalize()


def _flat(u):
    return np.concatenate([u[k].reshape(-1).double().numpy() for k in KEYS])


def _unflat(vec):
    out, pos = {}, 0
    for k in KEYS:
        n = TEMPLATE[k].numel()
        out[k] = vec[pos:pos + n]
        pos += n
    return out


def _close(res, ref_vec, rtol=1e-6, atol=1e-7):
    ref = _unflat(ref_vec)
    for k in KEYS:
        np.testing.assert_allclose(res.update[k].reshape(-1).double().numpy(), ref[k], rtol=rtol, atol=atol)


@pytest.mark.parametrize("name,args", [("mean", (None,)), ("median", (None,)), ("trimmed", ("0", "0.1", "0.25")),
                                       ("krum", ("0", "1", "1:3")), ("clip", ("0.5", "median*2", "3:module",
                                                                              "median*1.5:module"))])
def test_every_built_in_keeps_the_contract(name, args):
    check_aggregator_plugin(plugins.load("aggregators", name), args)


def test_mean_is_the_accumulator_bitwise():
    ups, samples = _updates(6), [3, 1, 4, 1, 5, 9]
    acc = UpdateAccumulator(MODULES, TEMPLATE, similarity=True, similarity_keys=SIM_KEYS)
    for cid, u in enumerate(ups):
        acc.add(cid, samples[cid], u)
    want = acc.finalize()
    got = _aggregate("mean", ups, samples)
    assert parse_aggregator(None) is MEAN and parse_aggregator("") is MEAN
    assert all(torch.equal(got.update[k], want.update[k]) for k in KEYS)
    assert got.similarity == want.similarity and got.key_sq_norm_weighted == want.key_sq_norm_weighted


@pytest.mark.parametrize("n,ints", [(1, False), (2, False), (5, False), (6, True), (7, True)])
def test_median_is_numpys(n, ints):
    ups = _updates(n, n, ints)
    res = _aggregate("median", ups, samples=list(range(1, n + 1)))
    ref = np.median(np.stack([_flat(u) for u in ups]), axis=0)
    _close(res, ref)
    assert res.weights == {c: 1.0 / n for c in range(n)}      # unweighted: a sample claim buys no influence


@pytest.mark.parametrize("beta,n,ints", [(0.0, 4, False), (0.1, 10, False), (0.2, 5, True), (0.34, 6, True),
                                         (0.1, 1, False), (0.3, 10, False)])
def test_trimmed_mean_is_numpys(beta, n, ints):
    ups = _updates(n, 7, ints)
    res = _aggregate(f"trimmed:{beta}", ups)
    x = np.sort(np.stack([_flat(u) for u in ups]), axis=0)
    t = int(math.floor(beta * n + 1e-9))
    _close(res, x[t:n - t].mean(axis=0))
    assert res.info == {"trimmed_per_side": t}


def _krum_ref(xs, f, m, weights):
    n = len(xs)
    d2 = np.array([[np.sum((xs[i] - xs[j]) ** 2) for j in range(n)] for i in range(n)])
    scores = [np.sort(np.delete(d2[i], i))[: n - f - 2].sum() for i in range(n)]
    keep = sorted(sorted(range(n), key=lambda i: (scores[i], i))[:m])
    w = np.array([weights[i] for i in keep], dtype=float)
    return keep, (w[:, None] * np.stack([xs[i] for i in keep])).sum(0) / w.sum()


@pytest.mark.parametrize("f,m,n", [(1, None, 5), (1, 2, 6), (2, None, 9), (0, 1, 3)])
def test_multi_krum_is_the_reference(f, m, n):
    ups = _updates(n, 11)
    ups[n - 1] = {k: v * 1e3 for k, v in ups[n - 1].items()}      # an outlier Krum must drop
    samples = [2 + i for i in range(n)]
    res = _aggregate(f"krum:{f}" + (f":{m}" if m else ""), ups, samples)
    keep, ref = _krum_ref([_flat(u) for u in ups], f, m or n - f, samples)
    assert res.info["selected"] == keep and n - 1 not in keep
    _close(res, ref)
    assert sum(res.weights.values()) == pytest.approx(1.0) and all(res.weights[c] == 0 for c in range(n)
                                                                     if c not in keep)


def test_krum_ties_go_to_the_lower_client_and_too_few_are_refused():
    base = _updates(1, 3)[0]
    ups = [base] * 5          # every score equal: the lowest ids are kept
    assert _aggregate("krum:1", ups).info["selected"] == [0, 1, 2, 3]
    with pytest.raises(AggregatorError, match="at least 5 participants"):
        check_phase(parse_aggregator("krum:1"), 4, TEMPLATE, KEYS, "round 0 phase full")
    with pytest.raises(AggregatorError, match="at least 5 updates"):
        _aggregate("krum:1", ups[:4])


def _norm(u, keys=KEYS):
    return math.sqrt(sum(float(u[k].double().square().sum()) for k in keys))


def test_clip_fixed_bound_scales_to_the_bound_and_is_the_mean_when_nothing_is_clipped():
    ups, samples = _updates(4), [1, 2, 3, 4]
    norms = [_norm(u) for u in ups]
    bound = float(np.median(norms))
    res = _aggregate(f"clip:{bound}", ups, samples)
    clipped = [{k: v * min(1.0, bound / nu) for k, v in u.items()} for u, nu in zip(ups, norms)]
    for c in clipped:
        assert _norm(c) <= bound * (1 + 1e-6)
    ref = sum(s * _flat(c) for s, c in zip(samples, clipped)) / sum(samples)
    _close(res, ref, rtol=1e-5, atol=1e-6)
    assert res.info["clipped"] == [c for c in range(4) if norms[c] > bound]
    loose = _aggregate(f"clip:{max(norms) * 2}", ups, samples)
    mean = _aggregate("mean", ups, samples)
    assert all(torch.equal(loose.update[k], mean.update[k]) for k in KEYS)
    assert loose.similarity == mean.similarity     # scaling keeps directions: S_m is the same measure


@pytest.mark.parametrize("n", [1, 4, 5])
def test_clip_per_module_at_a_multiple_of_the_median_norm(n):
    ups = _updates(n, 5)
    res = _aggregate("clip:median*1.5:module", ups)
    clipped = [dict(u) for u in ups]
    for mod, keys in MODULES.items():
        norms = [_norm(u, keys) for u in ups]
        bound = 1.5 * float(np.median(norms))
        assert res.info["bound"][mod] == pytest.approx(bound)
        for c, nu in zip(clipped, norms):
            for k in keys:
                c[k] = c[k] * min(1.0, bound / nu)
    _close(res, np.mean([_flat(c) for c in clipped], axis=0), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("rule", ["mean", "median", "trimmed:0.2", "krum:1", "clip:1", "clip:median*2"])
def test_nan_is_refused_before_any_rule(rule):
    ups = _updates(5)
    ups[2]["a.b"][3] = float("nan")
    with pytest.raises(UpdateRejected, match="client 2: tensor a.b contains NaN"):
        _aggregate(rule, ups)


@pytest.mark.parametrize("rule", ["median", "trimmed:0.2", "krum:1"])
def test_similarity_and_moments_are_measured_against_the_applied_change(rule):
    ups, samples = _updates(6, 2), [5, 1, 2, 2, 3, 1]
    res = _aggregate(rule, ups, samples)
    for mod, keys in MODULES.items():
        sim = [k for k in keys if k in SIM_KEYS]
        g = np.concatenate([res.update[k].reshape(-1).double().numpy() for k in sim])
        cos = [float(g @ f) / (np.linalg.norm(g) * np.linalg.norm(f)) for f in
               (np.concatenate([u[k].reshape(-1).double().numpy() for k in sim]) for u in ups)]
        assert res.similarity[mod] == pytest.approx(np.mean(cos), rel=1e-7)
    for k in KEYS:
        g = res.update[k].double().numpy()
        spread = sum(res.weights[c] * np.sum((u[k].double().numpy() - g) ** 2) for c, u in enumerate(ups))
        assert res.key_sq_norm_weighted[k] - np.sum(g ** 2) == pytest.approx(spread, rel=1e-6)


def test_a_held_rule_that_would_not_fit_is_refused_in_one_line():
    med = parse_aggregator("median")
    need = 20 * 4 * sum(t.numel() for t in TEMPLATE.values())
    check_phase(med, 20, TEMPLATE, KEYS, "round 0 phase full", available=need * 2)
    with pytest.raises(AggregatorError) as e:
        check_phase(med, 20, TEMPLATE, KEYS, "round 3 phase full", available=need)
    assert "\n" not in str(e.value) and "holds every update" in str(e.value) and "round 3" in str(e.value)
    check_phase(parse_aggregator("clip:5"), 20, TEMPLATE, KEYS, "x", available=1)     # streaming: holds nothing


@pytest.mark.parametrize("spec,fix", [("nope", "unknown aggregator"), ("trimmed:0.5", "0 <= B < 0.5"),
                                      ("trimmed", "0 <= B < 0.5"), ("krum:x", "krum:1"), ("clip:-1", "clip:5"),
                                      ("clip:median*0", "clip:5"), ("clip:5:layer", "clip:5"),
                                      ("median:3", "no argument"), ("mean:1", "no argument")])
def test_bad_specs_are_one_line_saying_how_to_fix_them(spec, fix):
    with pytest.raises(AggregatorError) as e:
        parse_aggregator(spec)
    assert fix in str(e.value) and "\n" not in str(e.value)
