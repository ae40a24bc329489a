"""Module-wise strategies on the out-of-tree `visuomotor` model: bytes and task metrics relative to FedAvg (t1).

Run:  OMP_NUM_THREADS=1 .venv/bin/python bench/bench_plugins_visuomotor.py [--rounds 10] [--clients 4]
Needs plugins/visuomotor and plugins/normselect installed (bin/bootstrap does it). Every method starts from the same
initial model and data (same seed); the baseline (fedavg, tau 1) runs in the same process.
"""

from __future__ import annotations

import argparse
import time

import torch

from modfl.core import plugins
from modfl.testing import build_federation

METHODS = [("t1", "fedavg", {}), ("m45", "static", {"modules": "45"}), ("m1", "static", {"modules": "1"}),
           ("a2", "adaptive", {"zeta": 2}), ("n2", "normselect", {"zeta": 2})]


def run(strategy: str, params: dict, rounds: int, clients: int, seed: int) -> dict:
    task_spec, model_spec = plugins.load("tasks", "reach"), plugins.load("models", "visuomotor")
    torch.manual_seed(seed)
    task = task_spec.factory(num_clients=clients, seed=seed, samples_per_client=128, batch_size=16)
    torch.manual_seed(seed)
    model = model_spec.factory("tiny")
    strat = plugins.load("strategies", strategy).factory(**params)
    t0 = time.perf_counter()
    summary = build_federation(model, task, strat, rounds=rounds, seed=seed).run()
    ev = summary["final_eval"]
    return {"bytes": summary["bytes_total"], "wall": time.perf_counter() - t0, "success": ev["test/success"],
            "action_mse": ev["test/action_mse"], "grip": ev["test/grip_accuracy"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    rows = {label: run(s, p, a.rounds, a.clients, a.seed) for label, s, p in METHODS}
    base = rows["t1"]
    print(f"visuomotor tiny, reach task, n={a.clients}, R={a.rounds}, 128 samples/client, seed {a.seed}")
    print(f"{'method':7} {'bytes':>10} {'bytes/t1':>9} {'action_mse':>11} {'mse/t1':>7} {'grip_acc':>9} "
          f"{'success':>8} {'wall/t1':>8}")
    for label, r in rows.items():
        print(f"{label:7} {r['bytes']:>10} {r['bytes'] / base['bytes']:>9.3f} {r['action_mse']:>11.4f} "
              f"{r['action_mse'] / base['action_mse']:>7.3f} {r['grip']:>9.3f} {r['success']:>8.3f} "
              f"{r['wall'] / base['wall']:>8.2f}")


if __name__ == "__main__":
    main()
