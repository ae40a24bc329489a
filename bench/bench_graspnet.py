"""graspnet-baseline vs EconomicGrasp on CPU: per-scene forward and forward+backward time and peak memory per preset,
both models measured in the same run.

    OMP_NUM_THREADS=2 .venv/bin/python bench/bench_graspnet.py [--models graspnet:tiny,graspnet:official,...]
        [--threads 2] [--iters 2] [--root ROOT]

Each (model, preset) runs in its own child process so its peak RSS is its own. graspnet scenes are frames of a
synthetic GraspNet-format root (`--root`, default: the `ci` preset generated into a temp cache) read with
label_format='graspnet' at the preset's point count, so forward+backward includes the label processing on real
label tensors; EconomicGrasp uses its own `synthetic_sample` clouds at its preset's point count, as in
bench_economicgrasp.py. Times are medians over the timed iterations after one warm-up (official: one timed).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

DEFAULT_MODELS = "graspnet:tiny,graspnet:official,economicgrasp:tiny,economicgrasp:official"


def timed(fn, iters: int) -> float:
    fn()  # warm-up
    out = []
    for _ in range(iters):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return statistics.median(out)


def _batch(model_name: str, model, root: str):
    if model_name == "graspnet":
        from modfl.grasp.reader import GraspNetFrames
        from modfl.models.graspnet import collate

        ds = GraspNetFrames(root, split="train", num_points=model.num_points, label_format="graspnet", augment=False)
        return collate([ds[0]])
    from modfl.models.economicgrasp import collate
    from modfl.models.economicgrasp.synthetic import synthetic_sample

    return collate([synthetic_sample(model.num_points, seed=0, table_half_extent=(0.3, 0.25))])


def child(spec: str, iters: int, threads: int, root: str) -> dict:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    name, preset = spec.split(":")
    if name == "graspnet":
        from modfl.models.graspnet import build_model
    else:
        from modfl.models.economicgrasp import build_model
    model = build_model(preset)
    batch = _batch(name, model, root)
    rss_built = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    def fwd():
        model.predict({"point_clouds": batch["point_clouds"]})

    def step():
        model.train()
        model.zero_grad(set_to_none=True)
        loss, _ = model.training_loss(batch)
        loss.backward()

    t_fwd = timed(fwd, iters)
    rss_fwd = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t_step = timed(step, iters)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return dict(model=name, preset=preset, points=int(model.num_points), seeds=int(model.num_seeds),
                params=sum(p.numel() for p in model.parameters()), fwd_s=t_fwd, fwd_bwd_s=t_step,
                rss_model_mb=rss_built, rss_fwd_mb=rss_fwd, rss_peak_mb=rss, iters=iters, threads=threads)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default=DEFAULT_MODELS)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=2)
    ap.add_argument("--root", default="")
    ap.add_argument("--out", default="", help="append each result as a JSON line here (resumable: done rows are kept)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.iters, args.threads, args.root)))
        return
    root = args.root
    if not root:
        from modfl.grasp.synth.generate import prepare_synthetic

        root = str(prepare_synthetic(os.path.join(tempfile.gettempdir(), "modfl-bench-graspnet"), "ci", procs=1,
                                     progress=False))
    done = {}
    if args.out and os.path.exists(args.out):
        for line in open(args.out):
            r = json.loads(line)
            done[f"{r['model']}:{r['preset']}"] = r
    results = []
    for spec in args.models.split(","):
        if spec in done:
            results.append(done[spec])
            continue
        iters = 1 if spec.endswith(":official") else args.iters
        out = subprocess.run([sys.executable, __file__, "--child", spec, "--iters", str(iters), "--threads",
                              str(args.threads), "--root", root], capture_output=True, text=True, check=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        results.append(r)
        if args.out:
            with open(args.out, "a") as f:
                f.write(json.dumps(r) + "\n")
    base = next((r for r in results if (r["model"], r["preset"]) == ("economicgrasp", "tiny")), results[0])
    print(f"## per scene, {args.threads} threads (B=1); ratios relative to {base['model']} {base['preset']} in this run")
    print("| model | preset | points | seeds | params | fwd (s) | fwd+bwd (s) | fwd vs base | fwd+bwd vs base | "
          "peak RSS (MB) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r['model']} | {r['preset']} | {r['points']} | {r['seeds']} | {r['params']:,} | {r['fwd_s']:.2f} | "
              f"{r['fwd_bwd_s']:.2f} | {r['fwd_s'] / base['fwd_s']:.2f}x | {r['fwd_bwd_s'] / base['fwd_bwd_s']:.2f}x | "
              f"{r['rss_peak_mb']:.0f} |")


if __name__ == "__main__":
    main()
