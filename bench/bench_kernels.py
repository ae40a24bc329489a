"""Issue 25's kernels against the ones before them, in one process: EconomicGrasp fwd+bwd (train step) and the
inference forward per preset, and `GraspPredictor.predict` per frame.

    OMP_NUM_THREADS=T .venv/bin/python bench/bench_kernels.py --threads T [--presets tiny,paper] [--repeats 5]
        [--device cuda] [--md table.md]

"old" swaps the pre-issue-25 kernels back in (`bench/kernel_switch.py`, `modfl/models/ops/reference.py`); old and
new alternate call by call on the same model and batch, and each figure is the best of --repeats, so a load change
hits both alike. The largest relative differences of loss, gradients and predictions are printed first. Peak RSS is not compared here (one process);
bench_economicgrasp.py measures it per preset in a child process.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "bench"))

from modfl.models.economicgrasp import build_model, collate  # noqa: E402
from modfl.models.economicgrasp.synthetic import synthetic_sample  # noqa: E402

import kernel_switch  # noqa: E402

TABLE = (0.3, 0.25)
DEVICE = torch.device("cpu")


def _sync() -> None:
    if DEVICE.type == "cuda":
        torch.cuda.synchronize()


def best_pair(fn, repeats: int) -> tuple[float, float]:
    """(old, new) best-of wall times, interleaved call by call after one warm-up of each."""
    times = {"old": [], "new": []}
    for i in range(repeats + 1):
        for which in ("old", "new"):
            (kernel_switch.use_old if which == "old" else kernel_switch.use_new)()
            _sync()
            t = time.perf_counter()
            fn()
            _sync()
            if i:
                times[which].append(time.perf_counter() - t)
    kernel_switch.use_new()
    return min(times["old"]), min(times["new"])


def model_rows(preset: str, repeats: int) -> list[tuple[str, float, float]]:
    torch.manual_seed(0)
    model = build_model(preset).to(DEVICE)
    batch = collate([synthetic_sample(model.num_points, seed=0, table_half_extent=TABLE)])

    def step():
        torch.manual_seed(1)  # view sampling in the labels draws from the global RNG
        model.train()
        model.zero_grad(set_to_none=True)
        loss, _ = model.training_loss(batch)
        loss.backward()
        return loss.detach(), [p.grad.clone() for p in model.parameters() if p.grad is not None]

    def fwd():
        model.eval()
        return model.predict(batch)

    state = {k: v.clone() for k, v in model.state_dict().items()}
    results = []
    for which in ("old", "new"):
        (kernel_switch.use_old if which == "old" else kernel_switch.use_new)()
        model.load_state_dict(state)  # BatchNorm running stats move in train mode; restart from the same state
        results.append((step(), fwd()))
    kernel_switch.use_new()
    model.load_state_dict(state)
    (l0, g0), p0 = results[0]
    (l1, g1), p1 = results[1]
    def rel(a, b):
        a, b = torch.as_tensor(a, dtype=torch.float64), torch.as_tensor(b, dtype=torch.float64)
        return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))
    print(f"{preset}: new vs old, largest relative difference: loss {rel(l1, l0):.1e}, gradients (largest tensor "
          f"entries) {max(rel(a, b) for a, b in zip(g1, g0) if b.abs().max() > 1e-6):.1e}, predictions "
          f"{max(rel(a[:, :-1], b[:, :-1]) for a, b in zip(p1, p0)):.1e}", flush=True)
    return [(f"{preset} fwd+bwd", *best_pair(step, repeats)), (f"{preset} fwd (predict)", *best_pair(fwd, repeats))]


def predictor_row(preset: str, repeats: int) -> tuple[str, float, float]:
    from bench_predict import synthetic_depth
    from modfl.grasp import GraspPredictor, Observation

    torch.manual_seed(0)
    model = build_model(preset, num_points=20000).to(DEVICE)
    predictor = GraspPredictor(model, num_points=20000)
    depth, K, mask = synthetic_depth()

    def frame():
        predictor.predict(Observation.from_depth(depth, K, mask=mask, depth_scale=1000.0), seed=0)

    return (f"{preset} GraspPredictor.predict (frame)", *best_pair(frame, repeats))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", default="tiny,paper")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--md", help="also write the table to this Markdown file")
    args = ap.parse_args()
    global DEVICE
    DEVICE = torch.device(args.device)
    torch.set_num_threads(args.threads)
    rows = []
    for preset in args.presets.split(","):
        rows += model_rows(preset, args.repeats)
        rows.append(predictor_row(preset, args.repeats))
        print(rows[-3:], flush=True)
    lines = [f"| {args.device}, {args.threads} threads, best of {args.repeats} | old (s) | new (s) | new / old |",
             "|---|---|---|---|"] + [f"| {name} | {old:.3f} | {new:.3f} | {new / old:.2f} |" for name, old, new in rows]
    print("\n" + "\n".join(lines))
    if args.md:
        with open(args.md, "a") as f:
            f.write("\n".join(lines) + "\n\n")


if __name__ == "__main__":
    main()
