"""Aggregation rules on 20 client updates of 3,191,658 float32 parameters (EconomicGrasp `paper` preset size, five
module tensors as in bench_aggregation.py): seconds per aggregation (best of repeats, rules interleaved) and the peak
memory each rule adds over the updates themselves (one child process per rule, VmHWM after minus before).

    .venv/bin/python bench/bench_robust.py [--clients 20] [--repeats 3] [--rules mean median ...]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import torch

from modfl.core.aggregator import parse_aggregator

SIZES = {"backbone": 3_191_658 - 1_539 - 416_556 - 601_142 - 84_185, "graspable": 1_539, "view": 416_556,
         "cy_group": 601_142, "grasp_head": 84_185}
RULES = ["mean", "clip:5", "clip:median*2", "median", "trimmed:0.1", "krum:2"]


def _updates(n: int):
    g = torch.Generator().manual_seed(0)
    common = {m: torch.randn(s, generator=g) for m, s in SIZES.items()}
    return [{m: 0.7 * common[m] + torch.randn(s, generator=g) for m, s in SIZES.items()} for _ in range(n)]


def aggregate(rule: str, updates) -> None:
    template = updates[0]
    agg = parse_aggregator(rule).start({m: [m] for m in SIZES}, template, similarity=True, weighting="samples",
                                       similarity_keys=None, clients=len(updates))
    for c, u in enumerate(updates):
        agg.add(c, 10 + c, u)
    agg.finalize()


def _child(rule: str, n: int) -> None:
    updates = _updates(n)
    aggregate("mean", updates[:1])             # imports and first-call allocations out of the measurement
    before = _hwm_kib()
    aggregate(rule, updates)
    print(json.dumps({"rule": rule, "peak_extra_mb": (_hwm_kib() - before) / 1024}))


def _hwm_kib() -> int:
    """This process's peak resident set (VmHWM; unlike ru_maxrss it is not inherited from the parent across exec)."""
    with open("/proc/self/status", encoding="ascii") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmHWM:"))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rules", nargs="*", default=RULES)
    ap.add_argument("--child", default=None)
    a = ap.parse_args()
    if a.child:
        return _child(a.child, a.clients)
    torch.set_num_threads(1)
    updates = _updates(a.clients)
    best = {r: float("inf") for r in a.rules}
    for _ in range(a.repeats):
        for r in a.rules:
            t0 = time.perf_counter()
            aggregate(r, updates)
            best[r] = min(best[r], time.perf_counter() - t0)
    mb = 4 * sum(SIZES.values()) / 2**20
    print(f"{a.clients} updates of {sum(SIZES.values()):,} float32 ({mb:.1f} MiB each), 1 thread, best of {a.repeats}")
    for r in a.rules:
        out = subprocess.run([sys.executable, __file__, "--child", r, "--clients", str(a.clients)],
                             capture_output=True, text=True, check=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
        peak = json.loads(out.stdout.strip().splitlines()[-1])["peak_extra_mb"]
        print(f"{r:>15}  {best[r]:7.3f} s  ({best[r] / best['mean']:5.2f} x mean)   peak +{peak:7.1f} MiB")


if __name__ == "__main__":
    main()
