"""Latency of `GraspPredictor.predict` per frame, split into pre-processing, network and post-processing, per
EconomicGrasp preset, at 20000 sampled points on a fixed number of CPU threads.

The frame is a synthetic 640x360 depth image (mm) of a tilted table with four spheres on it, with intrinsics and a
workspace mask (a 0.6 x 0.5 m patch of the table, about 97k observed points), as a robot would give it; post-processing uses the defaults (collision filter at 0.01, NMS,
top 50). Weights are untrained (seeded): latency depends on the architecture and the seed count, not on training.
Figures are medians over the timed calls after one warm-up call; the last column is each preset's total as a ratio
of `tiny`'s, measured in the same run. Results are appended to --out (JSON lines) and presets already there are
skipped, so an interrupted run resumes.

    OMP_NUM_THREADS=2 .venv/bin/python bench/bench_predict.py --threads 2 [--device cuda] [--out bench/predict.jsonl]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch

PRESETS = ("tiny", "paper", "official")


def synthetic_depth(width: int = 640, height: int = 360) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(uint16 depth in mm, K, workspace mask) of a table tilted 30 degrees away from the camera, with four objects on it."""
    fx = fy = 0.9 * width
    K = np.array([[fx, 0, (width - 1) / 2], [0, fy, (height - 1) / 2], [0, 0, 1.0]])
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rays = np.stack([(u - K[0, 2]) / fx, (v - K[1, 2]) / fy, np.ones_like(u, dtype=float)], -1)
    n = np.array([0.0, -np.cos(np.pi / 6), -np.sin(np.pi / 6)])  # the table's normal, towards the camera
    p0 = np.array([0.0, 0.1, 0.7])
    t = (p0 @ n) / (rays @ n)
    z = np.where(t > 0, t, np.inf)
    rng = np.random.default_rng(0)
    for _ in range(4):  # spheres standing in for objects: rays hitting them are nearer than the table
        r = rng.uniform(0.02, 0.05)
        along = np.cross(n, [1.0, 0.0, 0.0])  # in the table plane, away from the camera
        c = p0 + rng.uniform(-0.15, 0.15) * np.array([1.0, 0.0, 0.0]) + rng.uniform(-0.1, 0.1) * along + r * n
        b = rays @ c
        a = (rays * rays).sum(-1)
        disc = b * b - a * (c @ c - r * r)
        hit = disc > 0
        tt = np.where(hit, (b - np.sqrt(np.where(hit, disc, 0))) / a, np.inf)
        z = np.minimum(z, tt)
    depth = np.where(np.isfinite(z) & (z < 1.5), np.round(z * 1000), 0).astype(np.uint16)
    # the workspace: a 0.6 x 0.5 m patch of the table around the objects (GraspNet's frames are masked likewise)
    pts = rays * z[..., None]
    along = np.cross(n, [1.0, 0.0, 0.0])
    mask = (np.abs((pts - p0) @ np.array([1.0, 0.0, 0.0])) < 0.3) & (np.abs((pts - p0) @ along) < 0.25)
    return depth, K, mask


def bench_preset(preset: str, device: str, calls: int, depth: np.ndarray, K: np.ndarray, mask: np.ndarray) -> dict:
    from modfl.grasp import GraspPredictor, Observation
    from modfl.models.economicgrasp import build_model

    torch.manual_seed(0)  # the weights only; the predictor itself uses no global RNG
    model = build_model(preset, num_points=20000).to(device)
    predictor = GraspPredictor(model, num_points=20000)
    rows = []
    for i in range(calls + 1):
        t0 = time.perf_counter()
        obs = Observation.from_depth(depth, K, mask=mask, depth_scale=1000.0)
        pred = predictor.predict(obs, seed=i)
        wall = time.perf_counter() - t0
        if i:  # the first call warms caches and allocators
            rows.append({**pred.timings, "wall_s": wall})
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    return {"preset": preset, "device": device, "threads": torch.get_num_threads(), "calls": calls,
            "observed_points": pred.counts["observed"], "sampled_points": pred.counts["sampled"],
            "raw_grasps": pred.counts["raw"], "returned": pred.counts["returned"], **{f"median_{k}": v for k, v in med.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--presets", default=",".join(PRESETS))
    ap.add_argument("--calls", type=int, default=0, help="timed calls per preset (0: 5 for tiny, 3 otherwise)")
    ap.add_argument("--out", type=Path, default=Path("bench/predict.jsonl"))
    ap.add_argument("--force", action="store_true", help="re-measure presets already in --out")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    depth, K, mask = synthetic_depth()
    done = {}
    if args.out.is_file() and not args.force:
        for line in args.out.read_text().splitlines():
            r = json.loads(line)
            if r["device"] == args.device and r["threads"] == args.threads:
                done[r["preset"]] = r
    for preset in args.presets.split(","):
        if preset in done:
            continue
        calls = args.calls or (5 if preset == "tiny" else 3)
        r = bench_preset(preset, args.device, calls, depth, K, mask)
        done[preset] = r
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with open(args.out, "a") as f:
            f.write(json.dumps(r) + "\n")
        print(f"measured {preset}", flush=True)
    base = done.get("tiny")
    print(f"device {args.device}, {args.threads} threads; per frame, median (ms)")
    print(f"{'preset':<9}{'pre':>8}{'network':>10}{'post':>8}{'total':>9}{'x tiny':>8}")
    for preset in args.presets.split(","):
        r = done[preset]
        total = r["median_pre_s"] + r["median_net_s"] + r["median_post_s"]
        ratio = total / (base["median_pre_s"] + base["median_net_s"] + base["median_post_s"]) if base else float("nan")
        print(f"{preset:<9}{1000 * r['median_pre_s']:>8.0f}{1000 * r['median_net_s']:>10.0f}"
              f"{1000 * r['median_post_s']:>8.0f}{1000 * total:>9.0f}{ratio:>8.2f}")


if __name__ == "__main__":
    main()
