"""FPS, cylinder query and kNN against brute-force Python references."""

import math

import numpy as np
import pytest
import torch

from modfl.models.ops import cylinder_query, furthest_point_sample, knn


def fps_reference(pts: np.ndarray, npoint: int) -> list[int]:
    n = len(pts)
    eligible = [float((p * p).sum()) > 1e-3 for p in pts]
    dist = [1e10 if e else -1.0 for e in eligible]
    picks, last = [0], 0
    for _ in range(1, npoint):
        best, besti = -2.0, 0
        for j in range(n):
            if eligible[j]:
                d = float(((pts[j] - pts[last]) ** 2).sum())
                dist[j] = min(dist[j], d)
            if dist[j] > best:
                best, besti = dist[j], j
        picks.append(besti)
        last = besti
    return picks


def test_fps_matches_reference_and_starts_at_zero():
    g = torch.Generator().manual_seed(0)
    pts = torch.rand((2, 60, 3), generator=g) + 0.2
    pts[1, 5] = 0.0  # at the origin: never picked (pointnet2 skip rule)
    idx = furthest_point_sample(pts, 20)
    for b in range(2):
        assert idx[b].tolist() == fps_reference(pts[b].double().numpy(), 20)
    assert (idx[:, 0] == 0).all()
    assert 5 not in idx[1].tolist()
    assert len(set(idx[0].tolist())) == 20


def test_fps_with_fewer_points_than_samples_repeats():
    pts = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]])
    idx = furthest_point_sample(pts, 6)[0].tolist()
    assert sorted(set(idx)) == [0, 1, 2]
    assert idx == fps_reference(pts[0].double().numpy(), 6)


def rot_z(theta: float) -> torch.Tensor:
    c, s = math.cos(theta), math.sin(theta)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def cylinder_reference(xyz, centers, rot, radius, hmin, hmax, nsample):
    b, m = centers.shape[:2]
    out = np.zeros((b, m, nsample), dtype=np.int64)
    for bi in range(b):
        for mi in range(m):
            found = []
            for ni in range(xyz.shape[1]):
                l = rot[bi, mi].T @ (xyz[bi, ni] - centers[bi, mi])
                if l[1] ** 2 + l[2] ** 2 < radius ** 2 and hmin < l[0] < hmax:
                    found.append(ni)
                    if len(found) == nsample:
                        break
            if found:
                out[bi, mi] = found + [found[0]] * (nsample - len(found))
    return out


@pytest.mark.parametrize("chunk", [1 << 22, 50])
def test_cylinder_query_matches_reference(chunk):
    g = torch.Generator().manual_seed(1)
    xyz = (torch.rand((2, 200, 3), generator=g) - 0.5) * 0.2
    centers = xyz[:, :30].clone()
    centers[1, 3] = 5.0  # far away: no match at all -> zeros
    rot = torch.stack([torch.stack([rot_z(0.3 * i + b) for i in range(30)]) for b in range(2)])
    idx = cylinder_query(xyz, centers, rot, 0.05, -0.02, 0.04, 16, chunk_elems=chunk)
    ref = cylinder_reference(xyz.double().numpy(), centers.double().numpy(), rot.double().numpy(), 0.05, -0.02, 0.04, 16)
    assert np.array_equal(idx.numpy(), ref)
    assert (idx[1, 3] == 0).all()
    counts = [len(set(r)) for r in ref.reshape(-1, 16).tolist()]
    assert max(counts) == 16 and min(c for c in counts) < 16  # both the truncation and the padding rule are exercised


def test_cylinder_axis_is_first_rotation_column():
    # with R = identity the cylinder axis is x: a point 3 cm along x is inside, 3 cm along y is not
    xyz = torch.tensor([[[0.0, 0.0, 0.0], [0.03, 0.0, 0.0], [0.0, 0.06, 0.0], [-0.03, 0.0, 0.0]]])
    idx = cylinder_query(xyz, xyz[:, :1], torch.eye(3).view(1, 1, 3, 3), 0.05, -0.02, 0.04, 4)
    assert idx[0, 0].tolist() == [0, 1, 0, 0]


def test_knn_matches_bruteforce():
    g = torch.Generator().manual_seed(2)
    ref = torch.rand((300, 3), generator=g, dtype=torch.float64)
    q = torch.rand((77, 3), generator=g, dtype=torch.float64)
    d = ((q[:, None] - ref[None]) ** 2).sum(-1)
    assert torch.equal(knn(ref, q, 1, chunk_elems=1000).squeeze(1), d.argmin(1))
    assert torch.equal(knn(ref, q, 4), torch.argsort(d, dim=1)[:, :4])


def test_knn_rejects_empty_reference():
    with pytest.raises(ValueError, match="non-empty"):
        knn(torch.zeros((0, 3)), torch.zeros((2, 3)))
