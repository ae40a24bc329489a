"""Sparse convolutions against dense torch conv3d / conv_transpose3d on small random voxel sets."""

import pytest
import torch
import torch.nn.functional as F

from modfl.models.ops import (SparseBatchNorm, SparseConv3d, SparseConvDown, SparseConvTransposeUp, SparseLevel,
                              SparseTensor, kernel_offsets, sparse_quantize)
from modfl.models.ops import sparse_tensor as st


def random_level(seed: int, batches: int = 2, box: int = 7, occupancy: float = 0.3) -> SparseLevel:
    g = torch.Generator().manual_seed(seed)
    coords = []
    for b in range(batches):
        occ = torch.rand((box, box, box), generator=g) < occupancy
        xyz = occ.nonzero() - box // 2 - 1  # include negative coordinates (floor semantics matter there)
        coords.append(torch.cat([torch.full((xyz.shape[0], 1), b), xyz], dim=1))
    uniq, _ = sparse_quantize(torch.cat(coords))
    perm = torch.randperm(uniq.shape[0], generator=g)  # row order must not matter
    return SparseLevel(uniq[perm])


def to_dense(coords: torch.Tensor, feats: torch.Tensor, lo: torch.Tensor, size: tuple[int, int, int], batches: int):
    dense = feats.new_zeros((batches, feats.shape[1]) + size)
    rel = coords[:, 1:] - lo
    dense[coords[:, 0], :, rel[:, 0], rel[:, 1], rel[:, 2]] = feats
    return dense


def from_dense(dense: torch.Tensor, coords: torch.Tensor, lo: torch.Tensor) -> torch.Tensor:
    rel = coords[:, 1:] - lo
    return dense[coords[:, 0], :, rel[:, 0], rel[:, 1], rel[:, 2]]


def me_to_dense_weight(kernel: torch.Tensor, k: int) -> torch.Tensor:
    """(K^3, Cin, Cout) in ME order -> (Cout, Cin, K, K, K) indexed [.., ix, iy, iz]."""
    offs = kernel_offsets(k) + (k // 2 if k % 2 else 0)
    w = kernel.new_zeros((kernel.shape[2], kernel.shape[1], k, k, k))
    w[:, :, offs[:, 0], offs[:, 1], offs[:, 2]] = kernel.permute(2, 1, 0)
    return w


def grads(out: torch.Tensor, g: torch.Tensor, *leaves):
    return torch.autograd.grad((out * g).sum(), leaves)


@pytest.fixture(params=["grid", "sorted"])
def lookup_path(request, monkeypatch):
    if request.param == "sorted":
        monkeypatch.setattr(st, "DENSE_GRID_MAX_CELLS", 0)
    return request.param


def test_kernel_offset_order_is_x_fastest():
    offs = kernel_offsets(3)
    assert offs.shape == (27, 3)
    assert offs[0].tolist() == [-1, -1, -1]
    assert offs[1].tolist() == [0, -1, -1]
    assert offs[3].tolist() == [-1, 0, -1]
    assert offs[9].tolist() == [-1, -1, 0]
    assert offs[13].tolist() == [0, 0, 0]
    assert kernel_offsets(2)[5].tolist() == [1, 0, 1]


@pytest.mark.parametrize("k", [3, 5])
def test_submanifold_matches_dense_conv3d(k, lookup_path):
    torch.manual_seed(0)
    level = random_level(1)
    cin, cout = 3, 4
    conv = SparseConv3d(cin, cout, kernel_size=k).double()
    feats = torch.randn(len(level), cin, dtype=torch.float64, requires_grad=True)
    out = conv(SparseTensor(feats, level)).F
    assert out.shape == (len(level), cout)

    lo = level.coords[:, 1:].min(0).values
    size = tuple((level.coords[:, 1:].max(0).values - lo + 1).tolist())
    dense_in = to_dense(level.coords, feats, lo, size, 2)
    w = me_to_dense_weight(conv.kernel, k)
    ref = from_dense(F.conv3d(dense_in, w, padding=k // 2), level.coords, lo)
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)

    g = torch.randn_like(out)
    gf, gk = grads(out, g, feats, conv.kernel)
    rf, rk = grads(ref, g, feats, conv.kernel)
    torch.testing.assert_close(gf, rf, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(gk, rk, rtol=1e-10, atol=1e-10)


def test_pointwise_conv_with_bias_is_matmul():
    level = random_level(2)
    conv = SparseConv3d(5, 6, kernel_size=1, bias=True).double()
    assert conv.kernel.shape == (5, 6) and conv.bias.shape == (1, 6)
    with torch.no_grad():
        conv.bias.normal_()
    feats = torch.randn(len(level), 5, dtype=torch.float64)
    torch.testing.assert_close(conv(SparseTensor(feats, level)).F, feats @ conv.kernel + conv.bias)


def _dense_box_even(coords: torch.Tensor):
    lo = torch.div(coords[:, 1:].min(0).values, 2, rounding_mode="floor") * 2
    hi = coords[:, 1:].max(0).values
    size = hi - lo + 1
    size = size + (size % 2)
    return lo, tuple(size.tolist())


def test_stride2_conv_matches_dense_conv3d(lookup_path):
    torch.manual_seed(3)
    level = random_level(4, box=8)
    cin, cout = 3, 5
    conv = SparseConvDown(cin, cout).double()
    feats = torch.randn(len(level), cin, dtype=torch.float64, requires_grad=True)
    out_t = conv(SparseTensor(feats, level))
    coarse = out_t.level
    assert coarse is level.coarser() and coarse.stride == 2
    expected = torch.unique(torch.cat([level.coords[:, :1], torch.div(level.coords[:, 1:], 2, rounding_mode="floor")], 1), dim=0)
    assert torch.equal(coarse.coords, expected)

    lo, size = _dense_box_even(level.coords)
    dense_in = to_dense(level.coords, feats, lo, size, 2)
    ref = from_dense(F.conv3d(dense_in, me_to_dense_weight(conv.kernel, 2), stride=2), coarse.coords,
                     torch.div(lo, 2, rounding_mode="floor"))
    torch.testing.assert_close(out_t.F, ref, rtol=1e-10, atol=1e-10)

    g = torch.randn_like(ref)
    for a, b in zip(grads(out_t.F, g, feats, conv.kernel), grads(ref, g, feats, conv.kernel)):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


def test_transposed_conv_matches_dense_conv_transpose3d(lookup_path):
    torch.manual_seed(5)
    level = random_level(6, box=8)
    coarse = level.coarser()
    cin, cout = 4, 3
    conv = SparseConvTransposeUp(cin, cout).double()
    feats = torch.randn(len(coarse), cin, dtype=torch.float64, requires_grad=True)
    out_t = conv(SparseTensor(feats, coarse))
    assert out_t.level is level

    lo, size = _dense_box_even(level.coords)
    clo = torch.div(lo, 2, rounding_mode="floor")
    csize = tuple(s // 2 for s in size)
    dense_in = to_dense(coarse.coords, feats, clo, csize, 2)
    # conv_transpose3d weight is (Cin, Cout, k, k, k): the ME kernel W[k] (Cin, Cout) placed at its offset
    w = me_to_dense_weight(conv.kernel, 2).transpose(0, 1)
    ref = from_dense(F.conv_transpose3d(dense_in, w, stride=2), level.coords, lo)
    torch.testing.assert_close(out_t.F, ref, rtol=1e-10, atol=1e-10)

    g = torch.randn_like(ref)
    for a, b in zip(grads(out_t.F, g, feats, conv.kernel), grads(ref, g, feats, conv.kernel)):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


def test_kernel_map_is_cached_per_level():
    level = random_level(7)
    assert level.kernel_map(3) is level.kernel_map(3)
    assert level.coarser() is level.coarser()


def test_batches_do_not_mix():
    # the same voxel in two batch entries must not see each other's features
    coords = torch.tensor([[0, 0, 0, 0], [1, 0, 0, 0], [1, 1, 0, 0]])
    level = SparseLevel(coords)
    conv = SparseConv3d(1, 1, 3).double()
    with torch.no_grad():
        conv.kernel.fill_(1.0)
    out = conv(SparseTensor(torch.tensor([[1.0], [10.0], [100.0]], dtype=torch.float64), level)).F
    assert out.squeeze(1).tolist() == [1.0, 110.0, 110.0]


def test_batchnorm_keeps_me_names_and_normalises_rows():
    bn = SparseBatchNorm(4)
    assert set(bn.state_dict()) == {"bn.weight", "bn.bias", "bn.running_mean", "bn.running_var", "bn.num_batches_tracked"}
    level = random_level(8)
    out = bn(SparseTensor(torch.randn(len(level), 4) * 3 + 2, level)).F
    torch.testing.assert_close(out.mean(0), torch.zeros(4), atol=1e-5, rtol=0)
