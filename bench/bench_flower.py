"""Per-phase overhead of modfl on Flower against the in-memory engine, same run on each engine.

    .venv/bin/python bench/bench_flower.py [--model toy] [--clients 4] [--rounds 3] [--strategy adaptive]
        [--engines memory,flower,loopback] [--opt=--scenes-per-client --opt=1 ...] [--flower-opt=...]

Each engine runs `modfl train` (memory, flower = the Simulation Engine on Ray) or `bin/flower-loopback` (a SuperLink
and one SuperNode per client on 127.0.0.1 with TLS and node auth) as its own process, from the same seed and config.
Reported per engine: the process wall time, the loop's wall time (summary `wall_s`, which excludes start-up and
shutdown), start-up + shutdown = the difference, and per phase the loop's phase wall time (metrics.jsonl `wall_s`);
the overhead of a phase is its wall time minus the memory engine's for the same (round, phase). Also checks that every
engine ends on the same final model (bitwise) and ledger. `uptime` is printed before and after.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from safetensors.torch import load_file

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def run_engine(engine: str, args, out: Path) -> dict:
    t0 = time.perf_counter()
    if engine == "loopback":
        cmd = [sys.executable, str(ROOT / "tools" / "flower_loopback.py"), "--workdir", str(out / "lb"),
               "--clients", str(args.clients), "--rounds", str(args.rounds), "--strategy", args.strategy,
               "--model", args.model, "--preset", args.preset, *[f"--opt={o}" for o in args.opt]]
    else:
        cmd = [str(BIN / "modfl"), "train", "--model", args.model, "--preset", args.preset, "--clients",
               str(args.clients), "--rounds", str(args.rounds), "--strategy", args.strategy, "--seed", "0",
               "--eval-every", "0", "--transport", engine, "--out", str(out), "--name", engine, "--json", *args.opt,
               *(args.flower_opt if engine == "flower" else [])]
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{engine} failed: {(r.stderr or r.stdout)[-3000:]}")
    last = json.loads(r.stdout.strip().splitlines()[-1])
    run_dir = Path(last["run_dir"])
    summary = json.loads((run_dir / "summary.json").read_text())
    phases = {(d["round"], d["phase_index"]): d for d in map(json.loads, (run_dir / "metrics.jsonl").read_text()
                                                             .splitlines()) if d["type"] == "phase"}
    return {"engine": engine, "process_s": wall, "loop_s": summary["wall_s"], "phases": phases, "dir": run_dir,
            "bytes": summary["bytes_total"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="toy")
    ap.add_argument("--preset", default="")
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--strategy", default="adaptive")
    ap.add_argument("--engines", default="memory,flower")
    ap.add_argument("--opt", action="append", default=[], help="extra modfl train option, e.g. --opt=--tau1=1")
    ap.add_argument("--flower-opt", action="append", default=[],
                    help="an option for the flower engine only, e.g. --flower-opt=--cpus-per-client=2")
    args = ap.parse_args()
    if not args.preset:
        args.preset = "tiny" if args.model == "toy" else "paper"
    print(f"uptime before: {_uptime()}")
    res = []
    with tempfile.TemporaryDirectory() as tmp:
        for e in args.engines.split(","):
            res.append(run_engine(e, args, Path(tmp) / e))
            print(f"  {e}: done ({res[-1]['process_s']:.1f} s)  uptime: {_uptime()}", flush=True)
        base = res[0]
        ref = load_file(str(base["dir"] / "final.safetensors"))
        print(f"\n{args.model} {args.preset}, {args.clients} clients, {args.rounds} round(s), {args.strategy}, "
              f"{len(base['phases'])} phases")
        print("| engine | process s | loop s | start-up + shutdown s | first phase s | later phases s (mean) | "
              "overhead per phase vs memory s (mean of later) | same final model and ledger |")
        print("|---|---|---|---|---|---|---|---|")
        for r in res:
            walls = [r["phases"][k]["wall_s"] for k in sorted(r["phases"])]
            over = [r["phases"][k]["wall_s"] - base["phases"][k]["wall_s"] for k in sorted(r["phases"])]
            fin = load_file(str(r["dir"] / "final.safetensors"))
            same = (all(torch.equal(fin[k], ref[k]) for k in ref)
                    and (r["dir"] / "ledger.csv").read_text() == (base["dir"] / "ledger.csv").read_text())
            later = walls[1:] or walls
            print(f"| {r['engine']} | {r['process_s']:.1f} | {r['loop_s']:.1f} | {r['process_s'] - r['loop_s']:.1f} "
                  f"| {walls[0]:.2f} | {statistics.mean(later):.2f} | "
                  f"{statistics.mean(over[1:] or over):+.2f} | {'yes' if same else 'NO'} |")
    print(f"uptime after: {_uptime()}")


if __name__ == "__main__":
    main()
