"""Benchmark the GPD data pipeline: synthetic generation, root size, loader throughput vs a training step.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_data.py --preset benchmark --procs 2 --out /tmp/modfl-bench-data

Prints (1) generation wall time of the object library (one-off) and of the scenes, as a ratio to the
5-minute target, (2) the root's size on disk, (3) GraspNetFrames samples/s at 20000 and 10000 points against the
EconomicGrasp training-step rate measured in the same process (ratio > 1: the loader is not the bottleneck).
"""

from __future__ import annotations

import argparse
import os
import shutil
import time
from pathlib import Path


def _du(root: Path) -> tuple[int, dict[str, int]]:
    total, parts = 0, {}
    for p in root.rglob("*"):
        if p.is_file():
            n = p.stat().st_size
            total += n
            top = p.relative_to(root).parts[0]
            parts[top] = parts.get(top, 0) + n
    return total, parts


def bench_generation(args) -> Path:
    from modfl.grasp.synth import generate as g

    p = g.preset_params(args.preset, **({"train_scenes": args.scenes} if args.scenes else {}))
    out = Path(args.out)
    if out.exists() and not args.reuse:
        if g.read_manifest(out) is None and any(out.iterdir()):
            raise SystemExit(f"{out} is not empty and not a synthetic root; refusing to delete it")
        shutil.rmtree(out)
    if args.reuse and g.read_manifest(out):
        print(f"reusing {out}")
        return out
    t: dict = {}
    t_start = time.perf_counter()
    g.generate_root(out, p, procs=args.procs, progress=not args.quiet, timings=t)
    t_total = time.perf_counter() - t_start
    n_train = len(p.scene_ids()["train"])
    n_test = 3 * p.test_scenes
    target = 300.0
    print(f"preset {args.preset}: {p.n_objects} objects, M={p.label_points}, grid 300x12x4, {p.width}x{p.height}, "
          f"{args.procs} procs")
    print(f"object library labels (one-off): {t['objects']:7.1f} s  ({t['objects'] / p.n_objects:.2f} s/object wall)")
    print(f"{n_train} train scenes x {p.views} views: {t['train']:7.1f} s  ({t['train'] / max(n_train, 1):.2f} s/scene wall)  "
          f"ratio to the {target:.0f} s target: {t['train'] / target:.2f}")
    print(f"{n_test} test scenes x {p.views} views: {t['test']:7.1f} s;  everything incl. pool start, digests and "
          f"manifest: {t_total:.1f} s")
    total, parts = _du(out)
    print(f"disk: {total / 1e6:.1f} MB  (" + ", ".join(f"{k} {v / 1e6:.1f}" for k, v in sorted(parts.items())) + ")")
    return out


def bench_loader(root: Path, args) -> None:
    import torch

    from modfl.grasp.reader import GraspNetFrames
    from modfl.models.economicgrasp.collate import collate
    from modfl.models.economicgrasp.model import EconomicGrasp
    from modfl.models.economicgrasp.presets import PRESETS

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    for n_points, preset in ((20000, "paper"), (10000, "tiny")):
        ds = GraspNetFrames(root, split="train", num_points=n_points, augment=True)
        n = min(len(ds), args.loader_samples)
        ds[0]  # warm the per-scene label cache the way a DataLoader worker would after its first sample
        t = time.perf_counter()
        samples = [ds[i] for i in range(n)]
        load_rate = n / (time.perf_counter() - t)
        cfg = dict(PRESETS[preset], num_points=n_points)
        torch.manual_seed(0)
        model = EconomicGrasp(**cfg)
        batch = collate(samples[:2])
        model.training_loss(batch)[0].backward()  # warm-up (kernel maps, allocator)
        t = time.perf_counter()
        steps = 2
        for _ in range(steps):
            model.zero_grad()
            model.training_loss(batch)[0].backward()
        train_rate = steps * 2 / (time.perf_counter() - t)
        print(f"loader @ {n_points} pts: {load_rate:6.1f} samples/s (1 process); EconomicGrasp '{preset}' train "
              f"(fwd+bwd, B=2): {train_rate:5.2f} samples/s; loader/train ratio {load_rate / train_rate:6.1f}x")
        del samples


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="benchmark")
    ap.add_argument("--scenes", type=int, default=None)
    ap.add_argument("--procs", type=int, default=2)
    ap.add_argument("--out", default="/tmp/modfl-bench-data")
    ap.add_argument("--reuse", action="store_true", help="reuse a complete root at --out")
    ap.add_argument("--loader-samples", type=int, default=40)
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()
    root = bench_generation(args)
    bench_loader(root, args)


if __name__ == "__main__":
    main()
