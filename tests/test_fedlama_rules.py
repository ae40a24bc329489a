"""FedLAMA's rules checked against the spec's test vectors and hand-computed cases (no training)."""

import json

import pytest
import torch

from modfl.core.accumulator import UpdateAccumulator
from modfl.core.partition import ModulePartition
from modfl.core.strategy import PhaseResult, StrategyContext
from modfl.errors import ConfigError
from modfl.strategies.fedlama import (FedLAMA, adjusts_after, assign_intervals, first_adjustment, is_weight_like,
                                      layer_discrepancy, spread_from_moments, sync_set)


# -- spec test vectors (specs/fedlama.md section 8) ----------------------------------------------------------------------
def test_interval_vector_crossing_layer_is_relaxed():
    assert assign_intervals([.1, .2, .3, .4], [1, 1, 1, 1], [True] * 4, 2) == [2, 2, 2, 1]
    # the paper's "stop before the crossing" reading
    assert assign_intervals([.1, .2, .3, .4], [1, 1, 1, 1], [True] * 4, 2, include_crossing=False) == [2, 2, 1, 1]


def test_interval_vector_permuted_dims_10():
    assert assign_intervals([.4, .1, .3, .2], [10] * 4, [True] * 4, 2) == [1, 2, 2, 2]


def test_interval_vector_eligibility_and_phi_4():
    k = assign_intervals([1e-4, 5e-3, 1e-2, 2e-3], [1000, 100, 10, 5000], [True, True, False, True], 4)
    assert k == [4, 1, 1, 4]


def test_sync_sets_r1_to_r4():
    k = [1, 2, 2, 1]
    assert [sync_set(t, k) for t in (1, 2, 3, 4)] == [[0, 3], [0, 1, 2, 3], [0, 3], [0, 1, 2, 3]]


def test_discrepancy_vector_through_the_accumulator():
    # u = 0, clients at +1 and -1 (dim 3), interval k = 2 of tau' = 5 steps
    acc = UpdateAccumulator({"m": ["w"]}, {"w": torch.zeros(3)}, similarity=False, weighting="uniform")
    acc.add(0, 10, {"w": torch.ones(3)})
    acc.add(1, 30, {"w": -torch.ones(3)})
    agg = acc.finalize()
    D = spread_from_moments(agg.key_sq_norm_weighted["w"], [agg.update["w"]])
    assert D == pytest.approx(3.0)
    d_tot, d_eff = layer_discrepancy(D, steps=2 * 5, dim=3)
    assert d_tot == pytest.approx(0.3) and d_eff == pytest.approx(0.1)


# -- schedule ---------------------------------------------------------------------------------------------------------------
def test_first_adjustment_follows_the_official_warmup():
    # official: 0-based epoch_id > 5 and a multiple of phi -> end of 1-based round 8 with phi = 2
    assert first_adjustment(2, 6) == 8 and first_adjustment(4, 6) == 8 and first_adjustment(3, 6) == 9
    assert first_adjustment(2, 0) == 2
    assert [t for t in range(1, 13) if adjusts_after(t, 2, 6)] == [8, 10, 12]


def test_zero_discrepancy_relaxes_every_eligible_layer():
    assert assign_intervals([0.0, 0.0, 0.0], [3, 1, 2], [True, False, True], 2) == [2, 1, 2]


def test_ties_are_broken_by_layer_order():
    # equal d_eff: the earlier layer is taken first; taking the 3-parameter layer first crosses at once
    assert assign_intervals([.5, .5], [3, 1], [True, True], 2) == [2, 1]
    assert assign_intervals([.5, .5], [1, 3], [True, True], 2) == [2, 2]


def test_weight_like_tensors_are_the_eligible_ones():
    assert is_weight_like("enc.0.weight", (32, 16))
    assert is_weight_like("conv.kernel", (8, 4, 4))
    assert not is_weight_like("enc.1.weight", (32,))        # BatchNorm gamma
    assert not is_weight_like("conv.bias", (1, 4))          # sparse-conv bias is 2-d but still a bias
    assert is_weight_like("enc.1.weight", None)             # unknown shape: counted (bounds only get looser)


# -- a hand-computed case with unequal client weights ---------------------------------------------------------------
# Three clients with 1, 2 and 3 samples (k_c = 1/6, 2/6, 3/6), three layers:
#   a.weight (dim 1):        0, 0, 2
#   b.weight (dim 3):        (0,0,0), (3,0,0), (4,0,0)
#   b.bias   (dim 1, never relaxed): 0, 3, 0
# 5 local steps per round, every layer synced every round (phi = 2, no warm-up), adjustment at the end of round 2.
# Weighted:   u = 1, 3, 1;  D = 1, 2, 2;  d_tot = .2, .4, .4;  d_eff = .2, .1333, .4;  total d = 1.
#             b.weight first: delta = .4 > 1 - lambda = 1 - 3/4 -> crosses, relaxed, stop  => k = [1, 2, 1]
# Unweighted: u = 2/3, 7/3, 1;  D = 8/9, 26/9, 2;  d_tot = 8/45, 26/45, 18/45;  d_eff = .1778, .1926, .4
#             a.weight first: delta = 8/52 < 1 - 1/4; then b.weight: delta = 34/52 > 0 -> relaxed  => k = [2, 2, 1]
CLIENT_VALUES = {
    0: {"a.weight": [[0.0]], "b.weight": [[0.0, 0.0, 0.0]], "b.bias": [0.0]},
    1: {"a.weight": [[0.0]], "b.weight": [[3.0, 0.0, 0.0]], "b.bias": [3.0]},
    2: {"a.weight": [[2.0]], "b.weight": [[4.0, 0.0, 0.0]], "b.bias": [0.0]},
}
SAMPLES = {0: 1, 1: 2, 2: 3}


def _ctx(rounds=2):
    part = ModulePartition.from_prefixes([("a", "a."), ("b", "b.")])
    key_bytes = {"a.weight": 4, "b.weight": 12, "b.bias": 4}
    return StrategyContext(partition=part, module_bytes={"a": 4, "b": 16}, key_bytes=key_bytes,
                           key_module={"a.weight": "a", "b.weight": "b", "b.bias": "b"}, num_clients=3,
                           client_samples=SAMPLES, rounds=rounds, local_epochs=1, seed=0)


def _result(r, phase, base):
    """Aggregate the clients' values as the server does: updates against its copy `base`, in client-id order."""
    keys = list(phase.upload_keys)
    groups = {}
    for k in keys:
        groups.setdefault(k.split(".")[0], []).append(k)
    acc = UpdateAccumulator(groups, base, similarity=False, weighting=phase.weighting)
    for c in (0, 1, 2):
        acc.add(c, SAMPLES[c], {k: torch.tensor(CLIENT_VALUES[c][k]) - base[k] for k in keys})
    agg = acc.finalize()
    return PhaseResult(round=r, phase=phase, participants=agg.participants, weights=agg.weights, similarity={},
                       update=agg.update, key_sq_norm_weighted=agg.key_sq_norm_weighted,
                       key_sq_norm_mean=agg.key_sq_norm_mean,
                       client_metrics={c: {"steps": 5, "samples": SAMPLES[c]} for c in (0, 1, 2)})


def _drive(weighted):
    s = FedLAMA(phi=2, warmup_rounds=0, weighted=weighted)
    s.setup(_ctx())
    # the server's copy is an arbitrary common base: the spread does not depend on it
    base = {"a.weight": torch.full((1, 1), 0.5), "b.weight": torch.full((1, 3), -1.0), "b.bias": torch.full((1,), 2.0)}
    for r in (0, 1):
        ph = s.begin_round(r)
        assert ph.name == "sync" and set(ph.upload_keys) == set(base) and ph.broadcast_keys == ph.upload_keys
        assert ph.weighting == ("samples" if weighted else "uniform")
        assert s.end_phase(r, ph, _result(r, ph, base)) is None
    return s


def test_hand_case_weighted_mean():
    s = _drive(weighted=True)
    assert s.d_tot == pytest.approx([0.2, 0.4, 0.4])
    assert s.d_eff == pytest.approx([0.2, 0.4 / 3, 0.4])
    assert s.intervals == [1, 2, 1]
    row = s.history[-1]
    assert row["relaxed"] == [1] and row["delta"] == pytest.approx(0.4) and row["lambda"] == pytest.approx(0.75)
    assert s.sync_keys(sync_set(3, s.intervals)) == ("a.weight", "b.bias")


def test_hand_case_unweighted_mean():
    s = _drive(weighted=False)
    assert s.d_tot == pytest.approx([8 / 45, 26 / 45, 18 / 45])
    assert s.d_eff == pytest.approx([8 / 45, 26 / 135, 18 / 45])
    assert s.intervals == [2, 2, 1]
    assert s.history[-1]["delta"] == pytest.approx(34 / 52)


def test_module_granularity_groups_a_module_into_one_layer():
    s = FedLAMA(phi=2, warmup_rounds=0, granularity="module", weighted=True)
    s.setup(_ctx())
    assert [lay.name for lay in s.layers] == ["a", "b"]
    base = {k: torch.zeros_like(torch.tensor(v)) for k, v in CLIENT_VALUES[0].items()}
    for r in (0, 1):
        ph = s.begin_round(r)
        s.end_phase(r, ph, _result(r, ph, base))
    # module b = b.weight + b.bias: D = 2 + 2 over 4 parameters and 5 steps
    assert s.d_tot == pytest.approx([0.2, 0.8]) and s.d_eff == pytest.approx([0.2, 0.2])
    assert s.dims == [1, 4]
    # equal d_eff: a goes first (delta .2 < 1 - 1/5), then b crosses and is relaxed too
    assert s.intervals == [2, 2]


def test_state_round_trips_through_json():
    s = _drive(weighted=True)
    t = FedLAMA(phi=2, warmup_rounds=0, weighted=True)
    t.setup(_ctx())
    t.load_state_dict(json.loads(json.dumps(s.state_dict())))
    assert t.state_dict() == s.state_dict()
    other = FedLAMA(phi=2, warmup_rounds=0, granularity="module")
    other.setup(_ctx())
    with pytest.raises(ConfigError, match="layers differ"):
        other.load_state_dict(s.state_dict())


# -- cost bound ---------------------------------------------------------------------------------------------------------
def test_cost_bound_brackets_both_hand_cases_and_is_not_exact():
    ctx = _ctx(rounds=5)
    s = FedLAMA(phi=2, warmup_rounds=0)
    s.setup(ctx)
    est = s.estimate_cost(ctx)
    assert not est.exact and "only be bounded" in est.note
    full = 20
    # rounds 3 and 5 are partial; relaxed: at least one weight-like tensor, at most both (8 or 16 bytes kept)
    per_client = lambda kept: 2 * (3 * full + 2 * kept)
    assert est.high == 3 * per_client(full - 4) + 3 * full
    assert est.low == 3 * per_client(4) + 3 * full


# -- bad input ------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kw, match", [({"phi": 1}, "--phi"), ({"tau_prime": 0}, "--tau-prime"),
                                       ({"warmup_rounds": -1}, "--warmup-rounds"),
                                       ({"granularity": "layer"}, "--granularity"),
                                       ({"clients_per_round": 0}, "--clients-per-round")])
def test_bad_parameters_are_config_errors(kw, match):
    with pytest.raises(ConfigError, match=match):
        FedLAMA(**kw)


def test_cohort_larger_than_federation_is_rejected():
    s = FedLAMA(clients_per_round=4)
    with pytest.raises(ConfigError, match="exceeds the federation's 3 clients"):
        s.setup(_ctx())


# -- the plugin contract kit (synthetic updates, real aggregation) -------------------------------------------------------
def test_contract_kit_before_relaxation_clients_stay_in_sync():
    from modfl.strategies.fedlama import PLUGIN
    from modfl.testing import check_strategy_plugin
    check_strategy_plugin(PLUGIN, {"clients_per_round": 2}, rounds=4, strict_sync=True)


@pytest.mark.parametrize("params", [{"warmup_rounds": 0}, {"warmup_rounds": 1, "granularity": "module",
                                                         "clients_per_round": 3, "weighted": True}])
def test_contract_kit_with_relaxed_layers(params):
    from modfl.strategies.fedlama import PLUGIN
    from modfl.testing import check_strategy_plugin
    # relaxed layers are local copies on purpose, so the kit's "upload only from the server's copy" rule is off
    check_strategy_plugin(PLUGIN, params, rounds=7, strict_sync=False)
