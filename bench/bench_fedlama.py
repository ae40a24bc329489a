"""FedLAMA vs FedAvg on the toy model: bytes moved and accuracy, as ratios to FedAvg run in the same process.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_fedlama.py [--clients 20] [--rounds 20] [--seeds 0 1 2]

Each configuration trains the same federation (same seed, data and initial model); the ledger gives the bytes.
Relaxing intervals needs the engine's Phase.upload_values (docs/fedlama.md); without it the script says so and stops.
"""

from __future__ import annotations

import argparse
import statistics
import time

from modfl.errors import UserError
from modfl.session import Assembled, resolve_config

CONFIGS = {
    "t1 (fedavg)": ("fedavg", {}),
    "fedlama tensor phi=2": ("fedlama", {"phi": 2}),
    "fedlama tensor phi=4": ("fedlama", {"phi": 4}),
    "fedlama module phi=2": ("fedlama", {"phi": 2, "granularity": "module"}),
}


def run(strategy, extra, clients, rounds, seed, heterogeneity):
    flags = {"strategy": strategy, "model": "toy", "clients": clients, "rounds": rounds, "seed": seed,
             "eval_every": 0}
    cfg = resolve_config(flags, {**extra, "heterogeneity": heterogeneity}, None)
    asm = Assembled(cfg, None)
    t0 = time.perf_counter()
    s = asm.federation.run()
    return s["bytes_total"], s["final_eval"]["test/accuracy"], time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--heterogeneity", type=float, default=1.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    a = ap.parse_args()
    res = {name: [] for name in CONFIGS}
    for seed in a.seeds:
        for name, (strategy, extra) in CONFIGS.items():
            try:
                res[name].append(run(strategy, extra, a.clients, a.rounds, seed, a.heterogeneity))
            except UserError as e:
                raise SystemExit(f"{name}: {e}")
    base_b = statistics.mean(b for b, _, _ in res["t1 (fedavg)"])
    base_t = statistics.mean(t for _, _, t in res["t1 (fedavg)"])
    print(f"toy model, n={a.clients}, R={a.rounds}, heterogeneity={a.heterogeneity}, seeds={a.seeds}")
    print(f"{'method':32s} {'GB':>9s} {'bytes/t1':>9s} {'accuracy':>14s} {'wall/t1':>8s}")
    for name, rows in res.items():
        b = statistics.mean(x for x, _, _ in rows)
        accs = [y for _, y, _ in rows]
        t = statistics.mean(z for _, _, z in rows)
        print(f"{name:32s} {b / 1e9:9.5f} {b / base_b:9.3f} {statistics.mean(accs):7.3f}±{statistics.pstdev(accs):.3f}"
              f" {t / base_t:8.2f}")


if __name__ == "__main__":
    main()
