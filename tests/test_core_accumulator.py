import math
import weakref

import pytest
import torch

from modfl.core.accumulator import UpdateAccumulator, UpdateRejected, similarity_by_definition
from modfl.core.federation import Federation
from modfl.core.transport import Reply


def acc_for(modules, shapes, **kw):
    template = {k: torch.zeros(s) for k, s in shapes.items()}
    return UpdateAccumulator(modules, template, **kw)


def test_weighted_fedavg_and_similarity_hand_computed():
    # k_c = |D_c| / sum: client 0 has 1 sample, client 1 has 3.
    d0, d1 = torch.tensor([1.0, 2.0]), torch.tensor([3.0, -2.0])
    acc = acc_for({"m": ["w"]}, {"w": (2,)})
    acc.add(0, 1, {"w": d0})
    acc.add(1, 3, {"w": d1})
    res = acc.finalize()
    # G = (1*[1,2] + 3*[3,-2]) / 4 = [2.5, -1]
    assert torch.allclose(res.update["w"], torch.tensor([2.5, -1.0]))
    assert res.weights == {0: 0.25, 1: 0.75}
    # S = 1/2 [ G.d0/(|G||d0|) + G.d1/(|G||d1|) ] = 1/2 [ 0.5/(sqrt(7.25) sqrt(5)) + 9.5/(sqrt(7.25) sqrt(13)) ]
    expected = 0.5 * (0.5 / (math.sqrt(7.25) * math.sqrt(5)) + 9.5 / (math.sqrt(7.25) * math.sqrt(13)))
    assert res.similarity["m"] == pytest.approx(expected, abs=1e-7)  # float32 accumulators


def test_uniform_weighting():
    acc = acc_for({"m": ["w"]}, {"w": (1,)}, weighting="uniform")
    acc.add(0, 1, {"w": torch.tensor([1.0])})
    acc.add(1, 9, {"w": torch.tensor([3.0])})
    assert acc.finalize().update["w"].item() == 2.0


def test_streaming_similarity_equals_definition():
    g = torch.Generator().manual_seed(0)
    modules = {"a": ["a.w", "a.b"], "b": ["b.w"]}
    shapes = {"a.w": (7, 5), "a.b": (5,), "b.w": (11,)}
    updates = [{k: torch.randn(s, generator=g) * (c + 1) for k, s in shapes.items()} for c in range(6)]
    # a module with one zero update: it adds 0 to U but still counts in n
    updates[2]["b.w"].zero_()
    weights = [3, 1, 4, 1, 5, 9]
    acc = acc_for(modules, shapes)
    for c, (u, w) in enumerate(zip(updates, weights)):
        acc.add(c, w, u)
    res = acc.finalize()
    ref = similarity_by_definition(updates, weights, modules)
    for m in modules:
        assert res.similarity[m] == pytest.approx(ref[m], abs=1e-6)
    tot = sum(weights)
    for k in shapes:
        want = sum(w * u[k] for w, u in zip(weights, updates)) / tot
        assert torch.allclose(res.update[k], want, atol=1e-6)


def test_zero_global_update_gives_undefined_similarity():
    # the clients' updates cancel: G_m = 0, the cosine is undefined (docs/architecture.md: S_m is None, ranked last)
    acc = acc_for({"m": ["w"]}, {"w": (2,)})
    acc.add(0, 1, {"w": torch.tensor([1.0, 0.0])})
    acc.add(1, 1, {"w": torch.tensor([-1.0, 0.0])})
    assert acc.finalize().similarity["m"] is None


def test_buffers_do_not_grow_with_clients_and_updates_are_not_retained():
    from modfl.core.accumulator import BLOCK
    shapes = {"w": (1000,), "v": (10, 10)}
    sizes = []
    for n in (2, 20):
        acc = acc_for({"m": ["w"], "n": ["v"]}, shapes)
        refs = []
        for c in range(n):
            u = {k: torch.randn(s) for k, s in shapes.items()}
            refs.append(weakref.ref(u["w"]))
            acc.add(c, 1, u)
            del u
            alive = sum(r() is not None for r in refs)
            assert alive == acc.pending <= BLOCK, "accumulator holds more client updates than one block"
        acc.finalize()
        assert all(r() is None for r in refs), "accumulator kept a reference to a client update"
        bufs = acc.buffers()
        sizes.append((len(bufs), sum(b.numel() for b in bufs)))
    # after finalize the unit-vector sum is released; before, A and U are the only model-sized buffers
    assert sizes[0] == sizes[1] == (2, 1000 + 100)


def test_two_model_sized_buffers_while_streaming():
    acc = acc_for({"m": ["w"]}, {"w": (500,)})
    for c in range(9):
        acc.add(c, 1, {"w": torch.randn(500)})
        assert [b.numel() for b in acc.buffers()] == [500, 500]


def test_rejected_update_leaves_the_sums_untouched():
    acc = acc_for({"m": ["w"]}, {"w": (2,)})
    acc.add(0, 1, {"w": torch.tensor([1.0, 1.0])})
    with pytest.raises(UpdateRejected):
        acc.add(1, 1, {"w": torch.tensor([float("inf"), 1.0])})
    acc.add(2, 1, {"w": torch.tensor([3.0, 1.0])})
    res = acc.finalize()
    assert res.update["w"].tolist() == [2.0, 1.0] and res.participants == (0, 2)


def test_rejects_out_of_order_bad_shapes_and_nonfinite():
    acc = acc_for({"m": ["w"]}, {"w": (2,)})
    acc.add(3, 1, {"w": torch.zeros(2)})
    with pytest.raises(RuntimeError, match="ascending"):
        acc.add(1, 1, {"w": torch.zeros(2)})
    with pytest.raises(UpdateRejected, match="shape"):
        acc.add(4, 1, {"w": torch.zeros(3)})
    with pytest.raises(UpdateRejected, match="NaN/Inf"):
        acc.add(5, 1, {"w": torch.tensor([float("nan"), 0.0])})
    with pytest.raises(UpdateRejected, match="missing"):
        acc.add(6, 1, {})
    with pytest.raises(UpdateRejected, match="sample count"):
        acc.add(7, 0, {"w": torch.zeros(2)})


def test_aggregation_is_bitwise_independent_of_arrival_order():
    g = torch.Generator().manual_seed(1)
    replies = [Reply(c, int(torch.randint(1, 50, (1,), generator=g)), {"w": torch.randn(1000, generator=g)})
               for c in range(12)]
    results = []
    for perm_seed in range(4):
        perm = torch.randperm(12, generator=torch.Generator().manual_seed(perm_seed)).tolist()
        arrived = [replies[i] for i in perm]
        acc = acc_for({"m": ["w"]}, {"w": (1000,)})
        for r in Federation._in_order(arrived, tuple(range(12))):
            acc.add(r.client_id, r.num_samples, r.update)
        res = acc.finalize()
        results.append((res.update["w"].clone(), res.similarity["m"]))
    for u, s in results[1:]:
        assert torch.equal(u, results[0][0]) and s == results[0][1]
