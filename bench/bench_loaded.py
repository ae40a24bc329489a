"""A training phase on a loaded machine: today's default (torch's default thread count, OpenMP's default wait policy)
against modfl's default (threads = the free cores, OpenMP's default wait policy), quiet and beside 1 and 2 busy
processes that this script spawns itself; `--passive-default` adds OMP_WAIT_POLICY=PASSIVE at torch's default thread
count (the policy modfl set before 2026-12-16 and dropped: 4x slower at 2 threads on a quiet machine).

    .venv/bin/python bench/bench_loaded.py [--steps 2] [--reps 3] [--loads 0,1,2] [--passive-default]

A "training phase" is `--steps` local steps (forward, backward, Adam step) of EconomicGrasp `tiny` on a one-scene
batch of a `synthetic_sample` cloud with a 0.6 x 0.5 m table (what one client does in a phase, shortened).

Fairness: the OpenMP wait policy is read once, when torch loads, so the two settings live in two worker processes
started once and kept for the whole run (same model, same batch, same warm state). The parent asks them for one timed
phase at a time, alternating the order (ABBA) inside each load level, so both see the same background load; a worker
that is not being timed blocks on its input pipe (it uses no CPU). The busy processes are pure-Python spin loops, one
core each, started before a load level and killed after it. The new default chooses its thread count at each phase,
as a run does at its start. The machine's own load average (other users) is printed before and after; medians are
reported.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

WORKER = r"""
import json, os, sys, time
sys.path.insert(0, sys.argv[1])
import torch
from modfl.core.threads import choose_threads
from modfl.models.economicgrasp import build_model, collate
from modfl.models.economicgrasp.synthetic import synthetic_sample
steps = int(sys.argv[2])
default_threads = torch.get_num_threads()
torch.manual_seed(0)
model = build_model("tiny")
batch = collate([synthetic_sample(model.num_points, seed=0, table_half_extent=(0.3, 0.25))])
opt = torch.optim.Adam(model.parameters(), lr=1e-3)
model.train()
for line in sys.stdin:
    mode = line.strip()
    n = choose_threads(0) if mode == "auto" else default_threads
    torch.set_num_threads(n)
    t = time.perf_counter()
    for _ in range(steps):
        opt.zero_grad(set_to_none=True)
        loss, _ = model.training_loss(batch)
        loss.backward()
        opt.step()
    print(json.dumps({"s": time.perf_counter() - t, "threads": n}), flush=True)
"""


def loadavg() -> str:
    with open("/proc/loadavg") as f:
        return " ".join(f.read().split()[:3])


def start_worker(policy: str | None, steps: int) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY", "MODFL_THREADS")}
    if policy:
        env["OMP_WAIT_POLICY"] = policy
    return subprocess.Popen([sys.executable, "-c", WORKER, ROOT, str(steps)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, env=env)


def ask(w: subprocess.Popen, mode: str) -> dict:
    w.stdin.write(mode + "\n")
    w.stdin.flush()
    line = w.stdout.readline()
    if not line:
        raise RuntimeError("worker died")
    return json.loads(line)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--loads", default="0,1,2")
    ap.add_argument("--passive-default", action="store_true",
                    help="also time OMP_WAIT_POLICY=PASSIVE with torch's default thread count (dropped default)")
    args = ap.parse_args()
    print(f"load average before: {loadavg()}; cpus usable: {len(os.sched_getaffinity(0))}", flush=True)
    old = start_worker(None, args.steps)        # today: torch's default threads, OpenMP's default wait policy
    new = start_worker(None, args.steps)        # modfl's default: threads from the free cores
    workers = {"old": (old, "default"), "new": (new, "auto")}
    if args.passive_default:
        # the wait policy alone at torch's thread count: what PASSIVE costs where auto picks every core (quiet box)
        workers["passive"] = (start_worker("PASSIVE", args.steps), "default")
    for w, mode in workers.values():
        ask(w, mode)                            # warm-up (allocator, kernels)
    results: dict[int, dict[str, list[dict]]] = {}
    for nbusy in [int(x) for x in args.loads.split(",")]:
        busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(nbusy)]
        try:
            time.sleep(1.0 if nbusy else 0.0)   # let the spinners get their cores
            res = {k: [] for k in workers}
            for rep in range(args.reps):
                order = tuple(workers) if rep % 2 == 0 else tuple(reversed(workers))
                for name in order:
                    w, mode = workers[name]
                    res[name].append(ask(w, mode))
            results[nbusy] = res
        finally:
            for b in busy:
                b.kill()
                b.wait()
        med = {k: statistics.median(r["s"] for r in v) for k, v in res.items()}
        thr = {k: sorted({r["threads"] for r in v}) for k, v in res.items()}
        print(f"busy={nbusy}: " + ", ".join(f"{k} {med[k]:.2f} s (threads {thr[k]})" for k in med)
              + f"; new/old {med['new'] / med['old']:.2f}", flush=True)
    for w, _ in workers.values():
        w.stdin.close()
        w.wait()
    med = {n: {k: statistics.median(r["s"] for r in v) for k, v in res.items()} for n, res in results.items()}
    summary = {"steps": args.steps, "reps": args.reps, "loadavg_after": loadavg(), "median_s": med}
    if 0 in med:
        q = med[0]["old"]
        summary["new_quiet_vs_old_quiet"] = med[0]["new"] / q
        if "passive" in med[0]:
            summary["passive_default_threads_quiet_vs_old_quiet"] = med[0]["passive"] / q
        for n in med:
            if n:
                summary[f"old_busy{n}_vs_old_quiet"] = med[n]["old"] / q
                summary[f"new_busy{n}_vs_old_quiet"] = med[n]["new"] / q
                summary[f"new_busy{n}_vs_new_quiet"] = med[n]["new"] / med[0]["new"]
    print(f"load average after: {loadavg()}")
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
