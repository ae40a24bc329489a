"""EconomicGrasp CPU benchmark: per-scene forward / forward+backward time and peak memory per preset, and the pure-torch
sparse convolution against a dense conv3d baseline on the same voxels.

    OMP_NUM_THREADS=2 .venv/bin/python bench/bench_economicgrasp.py [--presets tiny,paper,official] [--threads 2]
        [--kernels new|old|old,new]

`--kernels old,new` runs every preset twice, with the pre-issue-25 kernels (`bench/kernel_switch.py`) and the current
ones, each in its own child: the peak RSS of each is then its own (issue 25: "peak memory not above today's").

Each preset runs in its own child process so its peak RSS is its own. Scenes are `synthetic_sample` clouds with a
0.6 x 0.5 m table, which at 20000 points gives ~11k voxels of 5 mm (about a GraspNet-1B frame); the tiny preset uses its
own point count. Times are medians over the timed iterations after one warm-up.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

import torch
import torch.nn.functional as F

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from modfl.models.economicgrasp import PRESETS, build_model, collate  # noqa: E402
from modfl.models.economicgrasp.synthetic import synthetic_sample  # noqa: E402
from modfl.models.ops import SparseConv3d, SparseLevel, SparseTensor, sparse_quantize, voxel_coordinates  # noqa: E402

TABLE = (0.3, 0.25)


def timed(fn, iters: int) -> float:
    fn()  # warm-up
    out = []
    for _ in range(iters):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return statistics.median(out)


def child(preset: str, iters: int, threads: int, kernels: str = "new") -> dict:
    torch.set_num_threads(threads)
    if kernels == "old":
        sys.path.insert(0, os.path.join(ROOT, "bench"))
        import kernel_switch
        kernel_switch.use_old()
    torch.manual_seed(0)
    model = build_model(preset)
    n = model.num_points
    batch = collate([synthetic_sample(n, seed=0, table_half_extent=TABLE)])
    coords, _ = sparse_quantize(voxel_coordinates(batch["point_clouds"], model.voxel_size))
    rss_built = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    def fwd():
        model.predict(batch)

    def step():
        model.train()
        model.zero_grad(set_to_none=True)
        loss, _ = model.training_loss(batch)
        loss.backward()

    t_fwd = timed(fwd, iters)
    rss_fwd = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t_step = timed(step, iters)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    params = sum(p.numel() for p in model.parameters())
    return dict(preset=preset, points=n, voxels=int(coords.shape[0]), seeds=model.num_seeds, params=params,
                fwd_s=t_fwd, fwd_bwd_s=t_step, rss_model_mb=rss_built, rss_fwd_mb=rss_fwd, rss_peak_mb=rss,
                iters=iters, threads=threads, kernels=kernels)


def conv_vs_dense(threads: int, iters: int) -> list[dict]:
    """Submanifold sparse conv vs dense conv3d on the bounding grid of the same scene's voxels (both fwd and fwd+bwd)."""
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    pts = torch.from_numpy(synthetic_sample(20000, seed=0, table_half_extent=TABLE)["point_clouds"])[None]
    coords, _ = sparse_quantize(voxel_coordinates(pts, 0.005))
    lo = coords[:, 1:].min(0).values
    size = (coords[:, 1:].max(0).values - lo + 1).tolist()
    rel = coords[:, 1:] - lo
    rows = []
    for k, cin, cout in [(3, 32, 32), (3, 64, 64), (5, 3, 32)]:
        conv = SparseConv3d(cin, cout, k)
        feats = torch.randn(coords.shape[0], cin, requires_grad=True)
        dense_w = torch.randn(cout, cin, k, k, k, requires_grad=True)
        dense_in = torch.zeros((1, cin, *size))
        dense_in[0, :, rel[:, 0], rel[:, 1], rel[:, 2]] = feats.detach().t()
        dense_in.requires_grad_(True)

        def sparse_fwd():
            # a fresh level each call, so the kernel-map build is included (it is cached once per forward in the model)
            with torch.no_grad():
                conv(SparseTensor(feats, SparseLevel(coords)))

        def sparse_step():
            conv(SparseTensor(feats, SparseLevel(coords))).F.sum().backward()

        def dense_fwd():
            with torch.no_grad():
                F.conv3d(dense_in, dense_w, padding=k // 2)

        def dense_step():
            F.conv3d(dense_in, dense_w, padding=k // 2).sum().backward()

        row = dict(kernel=k, cin=cin, cout=cout, voxels=int(coords.shape[0]), grid_cells=int(torch.tensor(size).prod()),
                   sparse_fwd_s=timed(sparse_fwd, iters), dense_fwd_s=timed(dense_fwd, iters),
                   sparse_fwd_bwd_s=timed(sparse_step, iters), dense_fwd_bwd_s=timed(dense_step, iters))
        row["fwd_speedup_vs_dense"] = row["dense_fwd_s"] / row["sparse_fwd_s"]
        row["fwd_bwd_speedup_vs_dense"] = row["dense_fwd_bwd_s"] / row["sparse_fwd_bwd_s"]
        rows.append(row)
    return rows


def kernel_rows(args) -> None:
    """Each preset with each kernel set, one child each: times and peak RSS side by side."""
    rows = []
    for preset in args.presets.split(","):
        for kernels in args.kernels.split(","):
            out = subprocess.run([sys.executable, __file__, "--child", preset, "--iters", str(args.iters),
                                  "--threads", str(args.threads), "--kernels", kernels],
                                 capture_output=True, text=True, check=True)
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(f"## per scene, {args.threads} threads (B=1), each kernel set in its own process")
    print("| preset | kernels | fwd (s) | fwd+bwd (s) | peak RSS after fwd (MB) | peak RSS (MB) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['preset']} | {r['kernels']} | {r['fwd_s']:.3f} | {r['fwd_bwd_s']:.3f} | {r['rss_fwd_mb']:.0f} | "
              f"{r['rss_peak_mb']:.0f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", default="tiny,paper,official")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=3, help="timed iterations (official uses at most 2)")
    ap.add_argument("--kernels", default="new", help="new, old or old,new (each in its own child process)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.iters, args.threads, args.kernels)))
        return
    if args.kernels != "new":
        kernel_rows(args)
        return

    results = []
    for preset in args.presets.split(","):
        if preset not in PRESETS:
            sys.exit(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
        iters = min(args.iters, 2) if preset == "official" else args.iters
        out = subprocess.run([sys.executable, __file__, "--child", preset, "--iters", str(iters),
                              "--threads", str(args.threads)], capture_output=True, text=True, check=True)
        results.append(json.loads(out.stdout.strip().splitlines()[-1]))
    base = next((r for r in results if r["preset"] == "official"), results[-1])
    print(f"## per scene, {args.threads} threads (B=1); ratios relative to preset {base['preset']!r} in this run")
    print("| preset | points | voxels | seeds | params | fwd (s) | fwd+bwd (s) | fwd+bwd vs base | peak RSS (MB) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r['preset']} | {r['points']} | {r['voxels']} | {r['seeds']} | {r['params']:,} | {r['fwd_s']:.3f} | "
              f"{r['fwd_bwd_s']:.3f} | {r['fwd_bwd_s'] / base['fwd_bwd_s']:.2f}x | {r['rss_peak_mb']:.0f} |")
    print()
    print(f"## sparse submanifold conv vs dense conv3d on the same voxels, {args.threads} threads")
    print("| kernel | Cin->Cout | voxels | dense grid cells | sparse fwd (ms) | dense fwd (ms) | fwd speed-up | "
          "sparse fwd+bwd (ms) | dense fwd+bwd (ms) | fwd+bwd speed-up |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in conv_vs_dense(args.threads, args.iters):
        print(f"| k{r['kernel']} | {r['cin']}->{r['cout']} | {r['voxels']} | {r['grid_cells']} | "
              f"{1e3 * r['sparse_fwd_s']:.1f} | {1e3 * r['dense_fwd_s']:.1f} | {r['fwd_speedup_vs_dense']:.1f}x | "
              f"{1e3 * r['sparse_fwd_bwd_s']:.1f} | {1e3 * r['dense_fwd_bwd_s']:.1f} | {r['fwd_bwd_speedup_vs_dense']:.1f}x |")


if __name__ == "__main__":
    main()
