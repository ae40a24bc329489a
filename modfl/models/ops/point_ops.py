"""Point-cloud operators that upstream gets from compiled pointnet2 / knn extensions, in plain torch.

- `furthest_point_sample`: deterministic FPS that starts at index 0 and, like the pointnet2 kernel, never picks points
  with |p|^2 <= 1e-3 after the first (they are treated as padding at the origin).
- `cylinder_query`: per centre, the first `nsample` points (in index order) inside the grasp-frame cylinder, padded with
  the first match (index 0 when there is none).
- `knn`: chunked exact nearest neighbours, 0-based indices (the upstream CUDA knn is 1-based).
- `ball_query`, `group_points`, `three_nn`, `three_interpolate` (+ `inverse_distance_weights`): the PointNet++ set
  abstraction / feature propagation ops graspnet-baseline uses, with pointnet2's index rules.
- `cylinder_query_multi`: the cylinder query for several hmax at once, sharing the gripper-frame coordinates.
"""

from __future__ import annotations

import torch

_FPS_ORIGIN_EPS = 1e-3


def furthest_point_sample(xyz: torch.Tensor, npoint: int) -> torch.Tensor:
    """(B, N, 3) -> (B, npoint) long indices.

    Greedy: the next pick is the point with the largest distance to the picked set (first index on ties). With fewer
    eligible points than `npoint` the remaining picks repeat (the running distance is then all zero and the first
    eligible index wins), as the CUDA kernel does. The loop over picks is inherent to FPS; each step is vectorised
    over the batch and the points.
    """
    if xyz.ndim != 3 or xyz.shape[-1] != 3:
        raise ValueError(f"furthest_point_sample expects (B, N, 3), got {tuple(xyz.shape)}")
    b, n, _ = xyz.shape
    if n == 0:
        raise ValueError("furthest_point_sample needs at least one point")
    out = torch.zeros((b, npoint), dtype=torch.long, device=xyz.device)
    if npoint == 0:
        return out
    pts = xyz.detach().float()
    cols = pts.permute(2, 0, 1).contiguous()  # (3, B, N): one contiguous plane per coordinate
    eligible = (pts * pts).sum(-1) > _FPS_ORIGIN_EPS
    # ineligible points hold -1: min(-1, d >= 0) keeps them at -1, so they never win while an eligible point exists
    dist = torch.where(eligible, torch.full((b, n), 1e10, device=xyz.device), torch.full((b, n), -1.0, device=xyz.device))
    rows = torch.arange(b, device=xyz.device)
    last = torch.zeros(b, dtype=torch.long, device=xyz.device)
    d = torch.empty((b, n), device=xyz.device)
    tmp = torch.empty((b, n), device=xyz.device)
    # in-place per-coordinate updates: a (B, N, 3) temporary and a reduction over its size-3 axis per step cost
    # several times more (and scale badly with threads on a loaded machine)
    for i in range(1, npoint):
        p = pts[rows, last]  # (B, 3)
        torch.sub(cols[0], p[:, 0:1], out=tmp)
        torch.mul(tmp, tmp, out=d)
        torch.sub(cols[1], p[:, 1:2], out=tmp)
        d.addcmul_(tmp, tmp)
        torch.sub(cols[2], p[:, 2:3], out=tmp)
        d.addcmul_(tmp, tmp)
        torch.minimum(dist, d, out=dist)
        last = torch.argmax(dist, dim=1)
        out[:, i] = last
    return out


def cylinder_query(xyz: torch.Tensor, centers: torch.Tensor, rot: torch.Tensor, radius: float, hmin: float,
                   hmax: float, nsample: int, chunk_elems: int = 1 << 22) -> torch.Tensor:
    """Indices (B, M, nsample) of points of `xyz` (B, N, 3) inside each centre's cylinder.

    A point p belongs to centre c with frame R (B, M, 3, 3) when, with l = R^T (p - c): l_y^2 + l_z^2 < radius^2 and
    hmin < l_x < hmax (all strict). The first `nsample` matches in index order are kept; missing slots repeat the first
    match, and a centre without any match gets index 0 everywhere.
    """
    b, n, _ = xyz.shape
    m = centers.shape[1]
    out = torch.zeros((b, m, nsample), dtype=torch.long, device=xyz.device)
    if m == 0 or n == 0:
        return out
    step = max(1, chunk_elems // max(1, b * n))
    slots = torch.arange(nsample, device=xyz.device)
    r2 = radius * radius
    with torch.no_grad():
        for s in range(0, m, step):
            e = min(m, s + step)
            d = xyz.unsqueeze(1) - centers[:, s:e].unsqueeze(2)  # (B, m, N, 3)
            local = torch.einsum("bmnj,bmjk->bmnk", d, rot[:, s:e])  # row vector (p - c) @ R == R^T (p - c)
            inside = (local[..., 1] ** 2 + local[..., 2] ** 2 < r2) & (local[..., 0] > hmin) & (local[..., 0] < hmax)
            rank = torch.cumsum(inside, dim=-1) - 1
            take = inside & (rank < nsample)
            bi, mi, ni = take.nonzero(as_tuple=True)
            block = torch.zeros((b, e - s, nsample), dtype=torch.long, device=xyz.device)
            block[bi, mi, rank[bi, mi, ni]] = ni
            count = inside.sum(-1).clamp(max=nsample)
            first = block[..., :1]
            out[:, s:e] = torch.where(slots < count.unsqueeze(-1), block, first)
    return out


def knn(reference: torch.Tensor, query: torch.Tensor, k: int = 1, chunk_elems: int = 1 << 24) -> torch.Tensor:
    """Indices (Q, k) of the k nearest rows of `reference` (R, D) for each row of `query` (Q, D); 0-based.

    Chunked over the queries so the distance matrix stays under `chunk_elems` entries. Ties go to the lower index.
    """
    if reference.shape[0] == 0:
        raise ValueError("knn needs a non-empty reference set")
    if k > reference.shape[0]:
        raise ValueError(f"knn asked for k={k} neighbours among {reference.shape[0]} reference points")
    step = max(1, chunk_elems // reference.shape[0])
    out = []
    with torch.no_grad():
        for s in range(0, query.shape[0], step):
            d = torch.cdist(query[s:s + step], reference, compute_mode="donot_use_mm_for_euclid_dist")
            if k == 1:
                out.append(d.argmin(dim=1, keepdim=True))
            else:
                out.append(torch.topk(d, k, dim=1, largest=False, sorted=True).indices)
    if not out:
        return torch.zeros((0, k), dtype=torch.long, device=reference.device)
    return torch.cat(out, dim=0)


def ball_query(xyz: torch.Tensor, centers: torch.Tensor, radius: float, nsample: int,
               chunk_elems: int = 1 << 22) -> torch.Tensor:
    """Indices (B, M, nsample) of points of `xyz` (B, N, 3) within `radius` of each centre (B, M, 3).

    pointnet2's rule: a point is taken when |p - c|^2 < radius^2 (strict); the first `nsample` hits in index order
    are kept, missing slots repeat the first hit, and a centre without any hit gets index 0 everywhere. Chunked over
    the centres so the (B, m, N) hit mask stays under `chunk_elems` entries.
    """
    b, n, _ = xyz.shape
    m = centers.shape[1]
    out = torch.zeros((b, m, nsample), dtype=torch.long, device=xyz.device)
    if m == 0 or n == 0 or nsample == 0:
        return out
    step = max(1, chunk_elems // max(1, b * n))
    r2 = radius * radius
    with torch.no_grad():
        cols = xyz.detach().permute(2, 0, 1).unsqueeze(2)  # (3, B, 1, N)
        for s in range(0, m, step):
            e = min(m, s + step)
            cc = centers[:, s:e].detach().permute(2, 0, 1).unsqueeze(-1)  # (3, B, m, 1)
            t = cols[0] - cc[0]
            d2 = t * t
            t = cols[1] - cc[1]
            d2.addcmul_(t, t)
            t = cols[2] - cc[2]
            d2.addcmul_(t, t)
            out[:, s:e] = _first_hits(d2 < r2, nsample)
    return out


def _first_hits(inside: torch.Tensor, nsample: int) -> torch.Tensor:
    """(B, m, N) bool -> (B, m, nsample): the first `nsample` True indices in order, padded with the first, 0 if none."""
    b, m, _ = inside.shape
    rank = torch.cumsum(inside, dim=-1, dtype=torch.int32) - 1
    bi, mi, ni = (inside & (rank < nsample)).nonzero(as_tuple=True)
    block = torch.zeros((b, m, nsample), dtype=torch.long, device=inside.device)
    block[bi, mi, rank[bi, mi, ni].long()] = ni
    count = inside.sum(-1).clamp(max=nsample)
    slots = torch.arange(nsample, device=inside.device)
    return torch.where(slots < count.unsqueeze(-1), block, block[..., :1])


def cylinder_query_multi(xyz: torch.Tensor, centers: torch.Tensor, rot: torch.Tensor, radius: float, hmin: float,
                         hmax_list, nsample: int, chunk_elems: int = 1 << 22) -> torch.Tensor:
    """`cylinder_query` for several `hmax` at once: (B, M, H, nsample) indices, one slice per hmax.

    The gripper-frame coordinates l = R^T (p - c) are computed once per chunk and reused for every hmax (the
    graspnet-baseline crop runs four separate queries, each recomputing the dense (B, M, N, 3) local frame).
    """
    b, n, _ = xyz.shape
    m = centers.shape[1]
    hs = [float(h) for h in hmax_list]
    out = torch.zeros((b, m, len(hs), nsample), dtype=torch.long, device=xyz.device)
    if m == 0 or n == 0 or nsample == 0:
        return out
    step = max(1, chunk_elems // max(1, b * n))
    r2 = radius * radius
    with torch.no_grad():
        pts = xyz.detach()
        for s in range(0, m, step):
            e = min(m, s + step)
            d = pts.unsqueeze(1) - centers[:, s:e].detach().unsqueeze(2)  # (B, m, N, 3)
            local = torch.einsum("bmnj,bmjk->bmnk", d, rot[:, s:e].detach())
            radial = local[..., 1] ** 2 + local[..., 2] ** 2 < r2
            above = radial & (local[..., 0] > hmin)
            for h, hmax in enumerate(hs):
                out[:, s:e, h] = _first_hits(above & (local[..., 0] < hmax), nsample)
    return out


def three_nn(unknown: torch.Tensor, known: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For each point of `unknown` (B, n, 3): distances (B, n, 3) and indices (B, n, 3) of its 3 nearest `known`
    (B, m, 3) points, nearest first; distances are Euclidean (pointnet2's kernel returns squares, its Python wrapper
    takes the root). Needs m >= 3."""
    if known.shape[1] < 3:
        raise ValueError(f"three_nn needs at least 3 known points, got {known.shape[1]}")
    with torch.no_grad():
        d2 = ((unknown.detach().unsqueeze(2) - known.detach().unsqueeze(1)) ** 2).sum(-1)  # (B, n, m)
        vals, idx = torch.topk(d2, 3, dim=-1, largest=False, sorted=True)
    return torch.sqrt(vals), idx


def three_interpolate(features: torch.Tensor, idx: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """(B, C, m) features, (B, n, 3) indices and weights -> (B, C, n) weighted sums; differentiable in features."""
    b, c, _ = features.shape
    n = idx.shape[1]
    gathered = torch.gather(features, 2, idx.reshape(b, 1, n * 3).expand(b, c, n * 3)).view(b, c, n, 3)
    return (gathered * weight.unsqueeze(1)).sum(-1)


def inverse_distance_weights(dist: torch.Tensor) -> torch.Tensor:
    """pointnet2's interpolation weights: 1 / (d + 1e-8), normalised over the 3 neighbours."""
    recip = 1.0 / (dist + 1e-8)
    return recip / recip.sum(dim=-1, keepdim=True)


def group_points(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(B, C, N) values and (B, M, K) indices -> (B, C, M, K); differentiable in values (backward = scatter-add)."""
    b, c, _ = values.shape
    _, m, k = idx.shape
    return torch.gather(values, 2, idx.reshape(b, 1, m * k).expand(b, c, m * k)).view(b, c, m, k)
