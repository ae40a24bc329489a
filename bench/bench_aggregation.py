"""Aggregation throughput: 20 client updates of 3,191,658 float32 parameters (EconomicGrasp `paper` preset size) with
module-wise similarity S_m, against a plain numpy sum of the same bytes (the memory-bandwidth proxy), the accumulator as
it was before issue 11 (float32 norms and BLAS dots: `accumulator_f32.py` next to this script) and, when flwr is
installed, Flower's `aggregate_arrayrecords` (weighted mean only, no similarity).

    .venv/bin/python bench/bench_aggregation.py [--clients 20] [--repeats 9] [--threads 1 2] [--layout modules]

`--layout modules` (default): one tensor per module (five large tensors); `--layout economicgrasp`: the `paper`
preset's own 224 travelling tensors (many small ones), same total size. Prints seconds per aggregation (best of
repeats, interleaved), the ratios (higher = faster than the baseline), and each implementation's largest relative
error of S_m against a float64 numpy reference.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from modfl.core.accumulator import UpdateAccumulator

import accumulator_f32      # bench/: the pre-issue-11 accumulator, the "before" of the same run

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
    ap.add_argument("--layout", choices=("modules", "economicgrasp"), default="modules")
    a = ap.parse_args()
    default_threads = torch.get_num_threads()
    thread_counts = a.threads or sorted({1, default_threads})
    g = torch.Generator().manual_seed(0)
    shapes, modules = _layout(a.layout)
    # a shared direction per tensor plus client noise, so S_m is a typical 0.3-0.7 rather than ~0
    common = {k: torch.randn(s, generator=g) for k, s in shapes.items()}
    updates = [{k: 0.7 * common[k] + torch.randn(s, generator=g) for k, s in shapes.items()} for _ in range(a.clients)]
    total = sum(int(np.prod(s)) for s in shapes.values())
    assert a.layout != "modules" or total == 3_191_658
    template = updates[0]
    samples = [10 + c for c in range(a.clients)]

    def agg_with(cls):
        def run():
            acc = cls(modules, template, similarity=True)
            for c, u in enumerate(updates):
                acc.add(c, samples[c], u)
            return acc.finalize()
        return run

    modfl_agg = agg_with(UpdateAccumulator)
    before_agg = agg_with(accumulator_f32.UpdateAccumulator)
    ref = _reference(updates, samples, modules)
    errors = [max(abs(r.similarity[m] - ref[m]) / abs(ref[m]) for m in modules) for r in (modfl_agg(), before_agg())]

    def modfl_mean_only():
        acc = UpdateAccumulator(modules, template, similarity=False)
        for c, u in enumerate(updates):
            acc.add(c, samples[c], u)
        return acc.finalize()

    flat_np = [np.concatenate([u[k].numpy().ravel() for k in shapes]) for u in updates]

    def numpy_sum():
        acc = np.zeros(total, dtype=np.float32)
        for x in flat_np:
            np.add(acc, x, out=acc)
        return acc

    flower = _flower(updates, samples)
    for threads in thread_counts:
        # numpy's sum is single-threaded whatever torch does, so it is the same baseline at every thread count
        torch.set_num_threads(threads)
        fns = [numpy_sum, modfl_agg, modfl_mean_only, before_agg] + ([flower] if flower is not None else [])
        _report(a.clients, total, len(shapes), interleaved_best(fns, a.repeats), errors, flower is not None)


def _layout(name):
    """(key -> shape, module -> keys) of the benchmarked update."""
    if name == "modules":
        return {m: (n,) for m, n in SIZES.items()}, {m: [m] for m in SIZES}
    from modfl.models.economicgrasp import build_model
    from modfl.core.partition import is_travelling
    model = build_model("paper")
    part = model.partition()
    shapes, modules = {}, {}
    for k, v in model.state_dict().items():
        if is_travelling(v):
            shapes[k] = tuple(v.shape)
            modules.setdefault(part.module_of(k), []).append(k)
    return shapes, modules


def _reference(updates, weights, modules):
    """S_m in numpy float64 (per-client cosines summed, then / n)."""
    total = float(sum(weights))
    out = {}
    for m, ks in modules.items():
        flats = [np.concatenate([u[k].numpy().astype(np.float64).ravel() for k in ks]) for u in updates]
        g = sum((w / total) * f for w, f in zip(weights, flats))
        gn = np.sqrt(g @ g)
        out[m] = sum(float(g @ f) / (gn * np.sqrt(f @ f)) for f in flats) / len(flats)
    return out


def _report(clients, total, ntensors, times, errors, have_flower):
    t_np, t_sim, t_mean, t_before = times[:4]
    gb = clients * total * 4 / 1e9
    print(f"clients={clients} params={total:,} tensors={ntensors} bytes/agg={gb:.3f} GB  "
          f"torch threads={torch.get_num_threads()}")
    print(f"numpy sum (baseline)          {t_np * 1e3:8.1f} ms  {gb / t_np:6.2f} GB/s")
    print(f"modfl mean + S_m              {t_sim * 1e3:8.1f} ms  {gb / t_sim:6.2f} GB/s  ratio vs numpy {t_np / t_sim:.2f}x"
          f"  S_m max rel. error {errors[0]:.1e}")
    print(f"modfl mean + S_m, before #11  {t_before * 1e3:8.1f} ms  {gb / t_before:6.2f} GB/s  ratio vs numpy "
          f"{t_np / t_before:.2f}x  S_m max rel. error {errors[1]:.1e}")
    print(f"  float64-accurate S_m costs {100 * (t_sim / t_before - 1):+.1f} % against before #11")
    print(f"modfl mean only               {t_mean * 1e3:8.1f} ms  {gb / t_mean:6.2f} GB/s  ratio vs numpy {t_np / t_mean:.2f}x")
    if not have_flower:
        print("flwr not available; skipping the Flower comparison (pip install 'modfl[flower]')")
        return
    t_fl = times[4]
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
