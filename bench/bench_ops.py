"""Point-op and kernel-map micro-benchmarks, each against a baseline measured in the same process.

    OMP_NUM_THREADS=2 .venv/bin/python bench/bench_ops.py [--threads 2]

- FPS 8000 -> 1024 (the loop over picks is inherent) vs a per-pick numpy loop doing the same arithmetic;
- cylinder query 1024 centres x 1024 points (the seeds-among-seeds crop of CGGI) vs a per-centre torch loop;
- kNN 1024 queries x 20000 references, chunked vs one full cdist;
- kernel-map build (k3) with the dense lookup grid vs sorted keys + searchsorted.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from modfl.models.economicgrasp.synthetic import synthetic_sample  # noqa: E402
from modfl.models.ops import SparseLevel, cylinder_query, furthest_point_sample, knn, sparse_quantize, voxel_coordinates  # noqa: E402
from modfl.models.ops import sparse_tensor  # noqa: E402


def timed(fn, iters=3):
    fn()
    ts = []
    for _ in range(iters):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def fps_numpy(pts: np.ndarray, npoint: int) -> np.ndarray:
    dist = np.full(len(pts), 1e10)
    out = np.zeros(npoint, np.int64)
    for i in range(1, npoint):
        dist = np.minimum(dist, ((pts - pts[out[i - 1]]) ** 2).sum(1))
        out[i] = int(dist.argmax())
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    rows = []

    pts = torch.rand((1, 8000, 3), generator=g) + 0.1
    t_ours = timed(lambda: furthest_point_sample(pts, 1024))
    t_base = timed(lambda: fps_numpy(pts[0].double().numpy(), 1024))
    rows.append(("FPS 8000->1024", t_ours, "numpy per-pick loop", t_base))

    seeds = (torch.rand((1, 1024, 3), generator=g) - 0.5) * 0.3
    ang = torch.rand(1024, generator=g) * 2 * math.pi
    rot = torch.zeros(1, 1024, 3, 3)
    rot[0, :, 0, 0], rot[0, :, 0, 1], rot[0, :, 1, 0], rot[0, :, 1, 1] = ang.cos(), -ang.sin(), ang.sin(), ang.cos()
    rot[0, :, 2, 2] = 1

    def cyl_loop():
        for m in range(1024):
            cylinder_query(seeds, seeds[:, m:m + 1], rot[:, m:m + 1], 0.05, -0.02, 0.04, 16)

    rows.append(("cylinder query 1024x1024", timed(lambda: cylinder_query(seeds, seeds, rot, 0.05, -0.02, 0.04, 16)),
                 "per-centre loop", timed(cyl_loop, 1)))

    ref = torch.rand((20000, 3), generator=g)
    q = torch.rand((1024, 3), generator=g)
    rows.append(("kNN 1024 x 20000 (chunked)", timed(lambda: knn(ref, q, 1, chunk_elems=1 << 22)),
                 "one full cdist", timed(lambda: torch.cdist(q, ref, compute_mode="donot_use_mm_for_euclid_dist").argmin(1))))

    cloud = torch.from_numpy(synthetic_sample(20000, seed=0, table_half_extent=(0.3, 0.25))["point_clouds"])[None]
    coords, _ = sparse_quantize(voxel_coordinates(cloud, 0.005))
    t_grid = timed(lambda: SparseLevel(coords).kernel_map(3))
    old = sparse_tensor.DENSE_GRID_MAX_CELLS
    sparse_tensor.DENSE_GRID_MAX_CELLS = 0
    t_sorted = timed(lambda: SparseLevel(coords).kernel_map(3))
    sparse_tensor.DENSE_GRID_MAX_CELLS = old
    rows.append((f"k3 kernel map, {coords.shape[0]} voxels, dense grid", t_grid, "sorted keys + searchsorted", t_sorted))

    print(f"| op ({args.threads} threads) | ours (ms) | baseline | baseline (ms) | speed-up |")
    print("|---|---|---|---|---|")
    for name, ours, bname, base in rows:
        print(f"| {name} | {1e3 * ours:.1f} | {bname} | {1e3 * base:.1f} | {base / ours:.1f}x |")


if __name__ == "__main__":
    main()
