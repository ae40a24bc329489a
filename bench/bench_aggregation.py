"""Aggregation throughput: 20 client updates of 3,191,658 float32 parameters (EconomicGrasp `paper` preset size) with
module-wise similarity S_m, against a plain numpy sum of the same bytes (the memory-bandwidth proxy) and, when flwr is
installed, Flower's `aggregate_arrayrecords` (weighted mean only, no similarity).

    .venv/bin/python bench/bench_aggregation.py [--clients 20] [--repeats 9] [--threads 1 2]

Prints seconds per aggregation (best of repeats) and the ratios; higher ratio = faster than the baseline.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from modfl.core.accumulator import UpdateAccumulator

# the paper preset's module sizes: official head sizes, backbone = 3,191,658 - heads
SIZES = {"backbone": 3_191_658 - 1_539 - 416_556 - 601_142 - 84_185, "graspable": 1_539, "view": 416_556,
         "cy_group": 601_142, "grasp_head": 84_185}


def interleaved_best(fns, repeats):
    """Best-of-repeats seconds for each function, run round-robin so load changes hit all of them alike."""
    best = [float("inf")] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - t0)
    return best


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--threads", type=int, nargs="*", default=None,
                    help="torch thread counts to time (default: 1 and the machine's default)")
    a = ap.parse_args()
    default_threads = torch.get_num_threads()
    thread_counts = a.threads or sorted({1, default_threads})
    g = torch.Generator().manual_seed(0)
    updates = [{m: torch.randn(n, generator=g) for m, n in SIZES.items()} for _ in range(a.clients)]
    total = sum(SIZES.values())
    assert total == 3_191_658
    template = updates[0]
    modules = {m: [m] for m in SIZES}
    samples = [10 + c for c in range(a.clients)]

    def modfl_agg():
        acc = UpdateAccumulator(modules, template, similarity=True)
        for c, u in enumerate(updates):
            acc.add(c, samples[c], u)
        return acc.finalize()

    def modfl_mean_only():
        acc = UpdateAccumulator(modules, template, similarity=False)
        for c, u in enumerate(updates):
            acc.add(c, samples[c], u)
        return acc.finalize()

    flat_np = [np.concatenate([u[m].numpy() for m in SIZES]) for u in updates]

    def numpy_sum():
        acc = np.zeros(total, dtype=np.float32)
        for x in flat_np:
            np.add(acc, x, out=acc)
        return acc

    flower = _flower(updates, samples)
    for threads in thread_counts:
        # numpy's sum is single-threaded whatever torch does, so it is the same baseline at every thread count
        torch.set_num_threads(threads)
        fns = [numpy_sum, modfl_agg, modfl_mean_only] + ([flower] if flower is not None else [])
        _report(a.clients, total, interleaved_best(fns, a.repeats), flower is not None)


def _report(clients, total, times, have_flower):
    t_np, t_sim, t_mean = times[:3]
    gb = clients * total * 4 / 1e9
    print(f"clients={clients} params={total:,} bytes/agg={gb:.3f} GB  torch threads={torch.get_num_threads()}")
    print(f"numpy sum (baseline)          {t_np * 1e3:8.1f} ms  {gb / t_np:6.2f} GB/s")
    print(f"modfl mean + S_m              {t_sim * 1e3:8.1f} ms  {gb / t_sim:6.2f} GB/s  ratio vs numpy {t_np / t_sim:.2f}x")
    print(f"modfl mean only               {t_mean * 1e3:8.1f} ms  {gb / t_mean:6.2f} GB/s  ratio vs numpy {t_np / t_mean:.2f}x")
    if not have_flower:
        print("flwr not available; skipping the Flower comparison (pip install 'modfl[flower]')")
        return
    t_fl = times[3]
    print(f"flwr aggregate_arrayrecords   {t_fl * 1e3:8.1f} ms  {gb / t_fl:6.2f} GB/s  "
          f"modfl (with S_m) speed-up vs flwr {t_fl / t_sim:.2f}x")


def _flower(updates, samples):
    """Flower's weighted mean over the same updates, or None when flwr is not installed."""
    try:
        from flwr.app import Array, ArrayRecord, MetricRecord, RecordDict
        from flwr.serverapp.strategy.strategy_utils import aggregate_arrayrecords
    except Exception:
        return None
    records = [RecordDict({"arrays": ArrayRecord({m: Array(t.numpy()) for m, t in u.items()}),
                           "metrics": MetricRecord({"num-examples": samples[c]})}) for c, u in enumerate(updates)]
    return lambda: aggregate_arrayrecords(records, "num-examples")


if __name__ == "__main__":
    main()
