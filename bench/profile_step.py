"""Where an EconomicGrasp step spends its time: the train step (training_loss + backward) and the inference forward
(`model.predict`), split by op, per preset and thread count.

    OMP_NUM_THREADS=T .venv/bin/python bench/profile_step.py --threads T [--presets tiny,paper] [--kernels new|old]

The ops are timed by wrapping them (wall time of each call, summed over the step; a wrapped op's backward is not in
its row but in "backward"). `--kernels old` swaps in the pre-issue-25 kernels (`modfl/models/ops/reference.py`), so
one script gives the before and after breakdowns. Medians over --iters steps after one warm-up.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections import defaultdict

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from modfl.models.economicgrasp import build_model, collate  # noqa: E402
from modfl.models.economicgrasp.synthetic import synthetic_sample  # noqa: E402

import kernel_switch  # noqa: E402  (bench/: swaps the old kernels in and out)

TABLE = (0.3, 0.25)
SPENT: dict[str, float] = defaultdict(float)


def wrap(owner, name: str, label: str):
    fn = getattr(owner, name)

    def timed(*a, **kw):
        t = time.perf_counter()
        try:
            return fn(*a, **kw)
        finally:
            SPENT[label] += time.perf_counter() - t
    setattr(owner, name, timed)


def instrument():
    import modfl.models.economicgrasp.heads as heads
    import modfl.models.economicgrasp.labels as labels
    import modfl.models.economicgrasp.model as model
    from modfl.models.ops import sparse_conv
    from modfl.models.ops.sparse_tensor import SparseLevel
    for cls in (sparse_conv.SparseConv3d, sparse_conv.SparseConvDown, sparse_conv.SparseConvTransposeUp):
        wrap(cls, "forward", "sparse conv fwd")
    wrap(SparseLevel, "kernel_map", "kernel maps")
    wrap(model, "furthest_point_sample", "FPS")
    wrap(labels, "knn", "kNN (labels)")
    wrap(heads, "cylinder_query", "cylinder query")
    wrap(model, "process_grasp_labels", "label processing (incl. kNN)")


def profile(preset: str, iters: int) -> dict[str, dict[str, float]]:
    torch.manual_seed(0)
    model = build_model(preset)
    batch = collate([synthetic_sample(model.num_points, seed=0, table_half_extent=TABLE)])
    result = {}

    def train_step():
        model.train()
        model.zero_grad(set_to_none=True)
        t = time.perf_counter()
        loss, _ = model.training_loss(batch)
        SPENT["forward (all)"] += time.perf_counter() - t
        t = time.perf_counter()
        loss.backward()
        SPENT["backward"] += time.perf_counter() - t

    def predict():
        model.eval()
        t = time.perf_counter()
        model.predict(batch)
        SPENT["forward (all)"] += time.perf_counter() - t

    for path, fn in (("train step", train_step), ("predict", predict)):
        runs = []
        for i in range(iters + 1):
            SPENT.clear()
            fn()
            if i:
                runs.append(dict(SPENT))
        result[path] = {k: statistics.median(r.get(k, 0.0) for r in runs) for k in runs[0]}
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", default="tiny,paper")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--kernels", choices=("new", "old"), default="new")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.kernels == "old":
        kernel_switch.use_old()
    instrument()
    for preset in args.presets.split(","):
        for path, spent in profile(preset, args.iters).items():
            total = spent["forward (all)"] + spent.get("backward", 0.0)
            print(f"\n{preset}, {path}, {args.threads} threads, {args.kernels} kernels: {1e3 * total:.0f} ms")
            print("| op | ms | share |\n|---|---|---|")
            for k, v in sorted(spent.items(), key=lambda kv: -kv[1]):
                print(f"| {k} | {1e3 * v:.0f} | {100 * v / total:.0f} % |")


if __name__ == "__main__":
    main()
