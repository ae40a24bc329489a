"""PointNet++ point ops (ball query, grouping, three-NN interpolation, multi-hmax cylinder query) and FPS's prefix
property against brute-force Python references."""

import math

import numpy as np
import torch

from modfl.models.ops import (ball_query, cylinder_query, cylinder_query_multi, furthest_point_sample, group_points,
                              inverse_distance_weights, three_interpolate, three_nn)


def ball_reference(xyz, centers, radius, nsample):
    b, m = centers.shape[:2]
    out = np.zeros((b, m, nsample), dtype=np.int64)
    for bi in range(b):
        for mi in range(m):
            hits = [j for j in range(xyz.shape[1])
                    if float(((xyz[bi, j] - centers[bi, mi]) ** 2).sum()) < radius * radius][:nsample]
            if hits:
                out[bi, mi] = hits + [hits[0]] * (nsample - len(hits))
    return out


def test_ball_query_matches_reference():
    g = torch.Generator().manual_seed(1)
    xyz = torch.rand((2, 300, 3), generator=g)
    centers = torch.cat([xyz[:, :20], torch.full((2, 1, 3), 5.0)], dim=1)  # the last centre has no neighbour
    got = ball_query(xyz, centers, 0.2, 8, chunk_elems=1000)  # small chunks exercise the chunking
    want = ball_reference(xyz.numpy(), centers.numpy(), 0.2, 8)
    assert np.array_equal(got.numpy(), want)
    assert (got[:, -1] == 0).all()
    # a sparse neighbourhood pads with the first hit
    counts = [(((xyz[0] - centers[0, i]) ** 2).sum(-1) < 0.04).sum().item() for i in range(20)]
    few = [i for i, c in enumerate(counts) if c < 8]
    for i in few:
        assert (got[0, i, counts[i]:] == got[0, i, 0]).all()


def test_group_points_gathers_and_backpropagates():
    vals = torch.randn(2, 4, 10, requires_grad=True)
    idx = torch.randint(0, 10, (2, 5, 3))
    out = group_points(vals, idx)
    for b in range(2):
        for m in range(5):
            for k in range(3):
                assert torch.equal(out[b, :, m, k], vals[b, :, idx[b, m, k]])
    out.sum().backward()
    counts = torch.zeros(2, 10)
    for b in range(2):
        for j in idx[b].reshape(-1).tolist():
            counts[b, j] += 1
    assert torch.equal(vals.grad, counts.unsqueeze(1).expand(2, 4, 10))


def test_three_nn_and_interpolate_match_reference():
    g = torch.Generator().manual_seed(2)
    unknown = torch.rand((2, 40, 3), generator=g, dtype=torch.float64)
    known = torch.rand((2, 12, 3), generator=g, dtype=torch.float64)
    feats = torch.randn((2, 5, 12), generator=g, dtype=torch.float64)
    dist, idx = three_nn(unknown, known)
    w = inverse_distance_weights(dist)
    interp = three_interpolate(feats, idx, w)
    for b in range(2):
        for i in range(40):
            d = [math.dist(unknown[b, i].tolist(), known[b, j].tolist()) for j in range(12)]
            order = sorted(range(12), key=lambda j: (d[j], j))[:3]
            assert idx[b, i].tolist() == order
            assert np.allclose(dist[b, i].numpy(), [d[j] for j in order])
            recip = [1.0 / (d[j] + 1e-8) for j in order]
            want = sum(r / sum(recip) * feats[b, :, j] for r, j in zip(recip, order))
            assert torch.allclose(interp[b, :, i], want)
    assert torch.allclose(w.sum(-1), torch.ones(2, 40, dtype=torch.float64))


def test_fps_prefix_property():
    """FPS over an FPS-ordered subset returns 0..k-1: what graspnet-baseline's `fp2_inds = sa1_inds[:, :k]` needs."""
    g = torch.Generator().manual_seed(3)
    xyz = torch.rand((2, 2000, 3), generator=g) + 0.1
    xyz[:, 500:520] = xyz[:, 100:101]  # duplicates: ties must not break the property
    first = furthest_point_sample(xyz, 256)
    sub = torch.gather(xyz, 1, first.unsqueeze(-1).expand(-1, -1, 3))
    second = furthest_point_sample(sub, 128)
    assert torch.equal(second, torch.arange(128).expand(2, 128))


def test_cylinder_query_multi_equals_single_queries():
    g = torch.Generator().manual_seed(4)
    xyz = torch.rand((2, 400, 3), generator=g) * 0.2
    centers = xyz[:, :30].clone()
    q, _ = torch.linalg.qr(torch.randn((2, 30, 3, 3), generator=g))
    hmax = (0.01, 0.02, 0.03, 0.04)
    multi = cylinder_query_multi(xyz, centers, q, 0.05, -0.02, hmax, 16, chunk_elems=5000)
    for h, hm in enumerate(hmax):
        assert torch.equal(multi[:, :, h], cylinder_query(xyz, centers, q, 0.05, -0.02, hm, 16))
