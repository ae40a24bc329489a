"""How fast a `paper` EconomicGrasp train step (fwd+bwd) and its inference forward could be on this CPU with its math unchanged: the floor set by
its dense matrix products alone, against the old and new kernels' measured step, in one process.

    OMP_NUM_THREADS=T .venv/bin/python bench/gemm_floor.py --threads T [--preset paper] [--repeats 3]

`torch.utils.flop_counter.FlopCounterMode` counts the FLOPs of every mm/bmm/addmm/conv the step runs (forward and
backward; the sparse convolutions are gather-GEMM-scatter, so their GEMMs are counted too), grouped by shape. Each
distinct GEMM shape is then timed alone (best of --repeats, the same matmul torch calls), which gives the time the
step's GEMMs need at this machine's real BLAS rate, with no gathers, scatters, FPS, labels or Python around them.
If that floor is above half the old kernels' step, issue 25's 0.5x target cannot be met without changing the math
(fewer FLOPs or lower precision). Printed: FLOPs, the floor, old and new step times, floor / old.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import Counter

import torch
from torch.utils.flop_counter import FlopCounterMode

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "bench"))

from modfl.models.economicgrasp import build_model, collate  # noqa: E402
from modfl.models.economicgrasp.synthetic import synthetic_sample  # noqa: E402

import kernel_switch  # noqa: E402

TABLE = (0.3, 0.25)


class _GemmShapes(torch.utils._python_dispatch.TorchDispatchMode):
    """Records (m, k, n, batch) of every mm/addmm/bmm the step dispatches (forward and backward)."""

    OPS = {torch.ops.aten.mm.default: "mm", torch.ops.aten.addmm.default: "addmm", torch.ops.aten.bmm.default: "bmm"}

    def __init__(self):
        super().__init__()
        self.shapes: Counter = Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kind = self.OPS.get(func)
        if kind == "mm":
            a, b = args[0], args[1]
            self.shapes[(1, a.shape[0], a.shape[1], b.shape[1])] += 1
        elif kind == "addmm":
            a, b = args[1], args[2]
            self.shapes[(1, a.shape[0], a.shape[1], b.shape[1])] += 1
        elif kind == "bmm":
            a, b = args[0], args[1]
            self.shapes[(a.shape[0], a.shape[1], a.shape[2], b.shape[2])] += 1
        return func(*args, **(kwargs or {}))


def gemm_seconds(shape: tuple[int, int, int, int], repeats: int) -> float:
    """Best-of time of one GEMM of this (batch, m, k, n)."""
    bsz, m, k, n = shape
    a = torch.randn(bsz, m, k) if bsz > 1 else torch.randn(m, k)
    b = torch.randn(bsz, k, n) if bsz > 1 else torch.randn(k, n)
    f = torch.bmm if bsz > 1 else torch.mm
    f(a, b)
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        f(a, b)
        best = min(best, time.perf_counter() - t)
    return best


def measure(name: str, fn, repeats: int) -> None:
    """Count fn's GEMMs, time them alone, and time fn with the old and the new kernels (interleaved, best of)."""
    kernel_switch.use_new()
    fn()
    counter, shapes = FlopCounterMode(display=False), _GemmShapes()
    with counter, shapes:
        fn()
    flops = counter.get_total_flops()
    gemm_flops = sum(2 * b * m * k * n * c for (b, m, k, n), c in shapes.shapes.items())
    floor = sum(gemm_seconds(s, repeats) * c for s, c in shapes.shapes.items())
    times = {"old": [], "new": []}
    for _ in range(repeats):
        for which in ("old", "new"):
            (kernel_switch.use_old if which == "old" else kernel_switch.use_new)()
            t = time.perf_counter()
            fn()
            times[which].append(time.perf_counter() - t)
    kernel_switch.use_new()
    old, new = min(times["old"]), min(times["new"])
    print(f"{name}, {torch.get_num_threads()} thread(s): FlopCounter {flops / 1e9:.1f} GFLOP; mm/addmm/bmm "
          f"{gemm_flops / 1e9:.1f} GFLOP in {sum(shapes.shapes.values())} calls of {len(shapes.shapes)} shapes")
    print(f"  GEMM floor {floor:.3f} s ({gemm_flops / floor / 1e9:.1f} GFLOP/s); old {old:.3f} s, new {new:.3f} s; "
          f"floor / old = {floor / old:.2f}, new / old = {new / old:.2f}, floor / new = {floor / new:.2f}")
    top = sorted(shapes.shapes.items(), key=lambda x: -2 * x[0][0] * x[0][1] * x[0][2] * x[0][3] * x[1])[:5]
    print("  largest GEMMs (batch, m, k, n) x calls: GFLOP")
    for (b, m, k, n), c in top:
        print(f"    ({b}, {m}, {k}, {n}) x {c}: {2 * b * m * k * n * c / 1e9:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    model = build_model(a.preset)
    batch = collate([synthetic_sample(model.num_points, seed=0, table_half_extent=TABLE)])

    def step():
        torch.manual_seed(1)
        model.train()
        model.zero_grad(set_to_none=True)
        loss, _ = model.training_loss(batch)
        loss.backward()

    def predict():
        model.eval()            # predict runs under no_grad (a dispatch mode does not see inference-mode tensors)
        model.predict(batch)

    measure(f"{a.preset} fwd+bwd", step, a.repeats)
    measure(f"{a.preset} predict forward", predict, a.repeats)


if __name__ == "__main__":
    main()
