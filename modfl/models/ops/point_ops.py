"""Point-cloud operators that upstream gets from compiled pointnet2 / knn extensions, in plain torch.

- `furthest_point_sample`: deterministic FPS that starts at index 0 and, like the pointnet2 kernel, never picks points
  with |p|^2 <= 1e-3 after the first (they are treated as padding at the origin).
- `cylinder_query`: per centre, the first `nsample` points (in index order) inside the grasp-frame cylinder, padded with
  the first match (index 0 when there is none).
- `knn`: chunked exact nearest neighbours, 0-based indices (the upstream CUDA knn is 1-based).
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
    eligible = (pts * pts).sum(-1) > _FPS_ORIGIN_EPS
    # ineligible points get -1 so they never win while any eligible point exists (all distances are >= 0)
    dist = torch.where(eligible, torch.full((b, n), 1e10, device=xyz.device), torch.full((b, n), -1.0, device=xyz.device))
    rows = torch.arange(b, device=xyz.device)
    last = torch.zeros(b, dtype=torch.long, device=xyz.device)
    for i in range(1, npoint):
        p = pts[rows, last].unsqueeze(1)
        d = ((pts - p) ** 2).sum(-1)
        dist = torch.where(eligible, torch.minimum(dist, d), dist)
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
