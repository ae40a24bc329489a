"""The default job (`modfl train --strategy adaptive --zeta 2`: EconomicGrasp tiny, 4 x 5 scenes, 12 rounds) with
issue 25's kernels and with the old ones (`bench/kernel_switch.py`), back to back in one process: wall time, final AP
and bytes of each, and whether the two runs are the same trajectory.

    .venv/bin/python bench/bench_default_kernels.py [--threads 2]
    .venv/bin/python bench/bench_default_kernels.py --suite suites/cpu.toml --method a2 --seed 0 --threads 1

With --suite, the run is that suite's (method, seed) run instead (issue 25's "one cpu-suite run"). Both runs' CPU
time (this process's, `time.process_time`) is printed beside the wall time: at one thread it is the compute, and a
competing load inflates it far less than the wall time.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))


DEFAULT = {"run": {"rounds": 12, "clients": 4}, "model": {"name": "economicgrasp"},
           "strategy": {"name": "adaptive", "zeta": 2}, "task": {"scenes_per_client": 5}}


def _config(suite: str | None, method: str | None, seed: int) -> dict:
    if suite is None:
        return json.loads(json.dumps(DEFAULT))
    from modfl.experiments.suite import load_suite, run_config
    s = load_suite(Path(suite))
    m = next((m for m in s.methods if m.label == method), None)
    if m is None:
        raise SystemExit(f"{suite} has no method {method!r}; its methods: {', '.join(x.label for x in s.methods)}")
    return run_config(s.shared, m, seed)


def _run(out: Path, threads: int, config: dict) -> tuple[float, float, dict]:
    from modfl.session import train
    cfg = json.loads(json.dumps(config))
    cfg["run"].update(threads=threads, out=str(out))
    t, c = time.perf_counter(), time.process_time()
    s = train(cfg)
    return time.perf_counter() - t, time.process_time() - c, s


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--suite", help="a suite file: run its --method/--seed run instead of the default job")
    ap.add_argument("--method")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    config = _config(a.suite, a.method, a.seed)
    from kernel_switch import old_kernels
    print("uptime before:", subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    with tempfile.TemporaryDirectory() as tmp:
        new_s, new_c, new = _run(Path(tmp) / "new", a.threads, config)
        with old_kernels():
            old_s, old_c, old = _run(Path(tmp) / "old", a.threads, config)
        lines = {k: [json.loads(x) for x in (Path(s["run_dir"]) / "metrics.jsonl").read_text().splitlines()]
                 for k, s in (("new", new), ("old", old))}
    for name, s, w, c in (("new", new, new_s, new_c), ("old", old, old_s, old_c)):
        print(f"{name} kernels: {w:.1f} s wall, {c:.1f} s CPU, overall AP {s['final_eval']['overall/AP']:.3f}, "
              f"{s['gb_total']:.6f} GB")
    picks = [[tuple(ln["trained"]) for ln in lines[k] if ln["type"] == "phase" and ln["phase"] == "partial"]
             for k in ("new", "old")]
    first = next((i for i, (x, y) in enumerate(zip(*picks)) if x != y), None)
    print(f"new / old wall: {new_s / old_s:.3f}, CPU: {new_c / old_c:.3f}; phase-2 module picks "
          + ("identical in every round" if first is None else f"first differ in round {first}: new {picks[0][first]}"
             f" vs old {picks[1][first]}"))
    print("uptime after:", subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())


if __name__ == "__main__":
    main()
