"""The default job (`modfl train --strategy adaptive --zeta 2`: EconomicGrasp tiny, 4 x 5 scenes, 12 rounds) with
issue 25's kernels and with the old ones (`bench/kernel_switch.py`), back to back in one process: wall time, final AP
and bytes of each, and whether the two runs are the same trajectory.

    .venv/bin/python bench/bench_default_kernels.py [--threads 2]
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


def _run(out: Path, threads: int) -> tuple[float, dict]:
    from modfl.session import train
    t = time.perf_counter()
    s = train({"run": {"rounds": 12, "clients": 4, "threads": threads, "out": str(out)},
               "model": {"name": "economicgrasp"}, "strategy": {"name": "adaptive", "zeta": 2},
               "task": {"scenes_per_client": 5}})
    return time.perf_counter() - t, s


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    from kernel_switch import old_kernels
    print("uptime before:", subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    with tempfile.TemporaryDirectory() as tmp:
        new_s, new = _run(Path(tmp) / "new", a.threads)
        with old_kernels():
            old_s, old = _run(Path(tmp) / "old", a.threads)
        lines = {k: [json.loads(x) for x in (Path(s["run_dir"]) / "metrics.jsonl").read_text().splitlines()]
                 for k, s in (("new", new), ("old", old))}
    for name, s, w in (("new", new, new_s), ("old", old, old_s)):
        print(f"{name} kernels: {w:.1f} s, overall AP {s['final_eval']['overall/AP']:.3f}, {s['gb_total']:.6f} GB")
    picks = [[tuple(ln["trained"]) for ln in lines[k] if ln["type"] == "phase" and ln["phase"] == "partial"]
             for k in ("new", "old")]
    first = next((i for i, (x, y) in enumerate(zip(*picks)) if x != y), None)
    print(f"new / old wall: {new_s / old_s:.3f}; phase-2 module picks "
          + ("identical in every round" if first is None else f"first differ in round {first}: new {picks[0][first]}"
             f" vs old {picks[1][first]}"))
    print("uptime after:", subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())


if __name__ == "__main__":
    main()
