"""Issue 25's faster kernels against the ones they replaced (modfl/models/ops/reference.py and the upstream layouts):
outputs and gradients bitwise equal where the arithmetic is unchanged, within 1e-5 relative where sums are split."""

import pytest
import torch
from torch import nn

from modfl.models.economicgrasp import build_model
from modfl.models.economicgrasp.heads import CylinderGrouping
from modfl.models.ops import (PointwiseConv1d, PointwiseConv2d, SparseConv3d, SparseLevel, SparseTensor,
                              sparse_quantize)
from modfl.models.ops.quantize import unique_rows
from modfl.models.ops.reference import submanifold_conv_reference, unique_rows_reference


def close(a: torch.Tensor, b: torch.Tensor, rel: float = 1e-5) -> bool:
    return bool((a - b).abs().max() <= rel * b.abs().max().clamp_min(1e-30))


def random_level(seed: int, box: int = 9, occupancy: float = 0.3) -> SparseLevel:
    g = torch.Generator().manual_seed(seed)
    parts = []
    for b in range(2):
        xyz = (torch.rand((box, box, box), generator=g) < occupancy).nonzero() - box // 2
        parts.append(torch.cat([torch.full((xyz.shape[0], 1), b), xyz], dim=1))
    coords, _ = sparse_quantize(torch.cat(parts))
    return SparseLevel(coords[torch.randperm(coords.shape[0], generator=g)])


@pytest.mark.parametrize("k", [3, 5])
def test_submanifold_conv_backward_is_bitwise_the_autograd_one(k):
    level = random_level(k)
    conv = SparseConv3d(6, 5, k)
    x = torch.randn(len(level), 6, requires_grad=True)
    g = torch.randn(len(level), 5)

    def run(fn):
        f = torch.tanh(x)  # a non-leaf input, as inside the backbone
        out = fn(f)
        return (out,) + torch.autograd.grad((out * g).sum(), (x, conv.kernel))

    new = run(lambda f: conv(SparseTensor(f, level)).F)
    old = run(lambda f: submanifold_conv_reference(f, conv.kernel, level.kernel_map(k)))
    for a, b in zip(new, old):
        assert torch.equal(a, b)


def test_unique_rows_is_torch_unique_over_rows():
    g = torch.Generator().manual_seed(0)
    for n in (0, 1, 500):
        c = torch.randint(-40, 40, (n, 4), generator=g)
        c[:, 0] %= 3
        for a, b in zip(unique_rows(c), unique_rows_reference(c)):
            assert torch.equal(a, b) and a.dtype == b.dtype


def test_unique_rows_falls_back_when_keys_would_overflow():
    c = torch.tensor([[0, 1 << 40, 0, 0], [0, -(1 << 40), 5, 1 << 30], [0, 1 << 40, 0, 0]])
    for a, b in zip(unique_rows(c), unique_rows_reference(c)):
        assert torch.equal(a, b)


@pytest.mark.parametrize("cls, base, shape", [(PointwiseConv1d, nn.Conv1d, (2, 7, 11)),
                                              (PointwiseConv2d, nn.Conv2d, (2, 7, 5, 3))])
def test_pointwise_convs_match_torch_convs(cls, base, shape):
    torch.manual_seed(0)
    new = cls(7, 4)
    torch.manual_seed(0)
    old = base(7, 4, 1)
    assert all(torch.equal(a, b) for a, b in zip(new.state_dict().values(), old.state_dict().values()))  # same init
    x = torch.randn(shape, requires_grad=True)
    g = torch.randn((shape[0], 4) + shape[2:])
    outs = []
    for m in (new, old):
        y = m(x)
        outs.append((y,) + torch.autograd.grad((y * g).sum(), (x, m.weight, m.bias)))
    for a, b in zip(*outs):
        assert a.shape == b.shape and close(a, b)


def test_cylinder_first_layer_matches_the_concatenated_tokens():
    torch.manual_seed(0)
    cg = CylinderGrouping(feat_dim=10, crop_dim=8, nsample=4)
    b, m, ns = 2, 6, 4
    rel = torch.randn(b, 3, m, ns, requires_grad=True)
    feats = torch.randn(b, 10, m, requires_grad=True)
    flat = torch.randint(0, m, (b, m * ns))
    g = torch.randn(b, 8, m, ns)
    grouped = torch.gather(feats, 2, flat.unsqueeze(1).expand(-1, 10, -1)).view(b, 10, m, ns)
    outs = []
    for y in (cg.first_layer(rel, feats, flat), cg.mlps.layer0(torch.cat([rel, grouped], dim=1))):
        outs.append((y,) + torch.autograd.grad((y * g).sum(), (rel, feats, cg.mlps.layer0.conv.weight)))
    for a, c in zip(*outs):
        assert close(a, c)


def test_voxel_graspable_head_matches_the_per_point_head():
    torch.manual_seed(0)
    model = build_model("tiny")
    v, c, b, n = 30, model.graspable.conv_graspable.in_channels, 2, 25
    feats = torch.randn(v, c, requires_grad=True)
    inverse = torch.randint(0, v, (b * n,))
    idx = torch.randint(0, n, (b, 7))
    point_feats = feats[inverse].view(b, n, -1).transpose(1, 2)
    old = nn.Conv1d.forward(model.graspable.conv_graspable, point_feats)
    obj, grasp = model._point_scores(feats, inverse, b, n)
    assert close(obj, old[:, :2]) and close(grasp, old[:, 2])
    seeds = model._seed_features(feats, inverse, idx)
    assert torch.equal(seeds, torch.gather(point_feats, 2, idx.unsqueeze(1).expand(-1, c, -1)))
