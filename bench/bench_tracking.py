"""Overhead of the TensorBoard and MLflow loggers (issue 27; target <= 2 % of the default job's wall time).

    .venv/bin/python bench/bench_tracking.py [--toy-reps 3] [--default] [--threads 2]

Two measurements, both in this one process and reported as ratios:
1. **A/B wall time**: the same run without loggers and with `--log tensorboard,mlflow`, interleaved (ABBA...) for the
   `toy` model (`--toy-reps` pairs), and once each for the default job (`--default`: EconomicGrasp tiny, a2, 12
   rounds, 4 x 5 scenes — ~5 min per run on a quiet 2-core machine). The logged runs share one output folder, so
   they share MLflow's default store `<out>/mlflow.db`, as a user's runs under `runs/` do: the first logged run of
   the process pays the one-time costs (the imports, MLflow creating the store's tables), which are reported
   separately; later runs show the steady-state cost.
2. **Time inside the loggers**: every event call of the logged run is timed (`Observers.emit` per observer), so the
   loggers' own seconds are known exactly even when a shared machine's load makes A/B wall times noisy; the first-use
   import time of `torch.utils.tensorboard` and `mlflow` is measured separately.
The load average is printed before and after; compare ratios only within one invocation.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def _timed_observers():
    """Patch Observers.emit to add each observer's seconds per event into a dict; returns the dict."""
    from modfl.core import observer as obs
    spent: dict[str, float] = defaultdict(float)
    real = obs.Observers.emit

    def emit(self, event, *args):
        items, off = self.items, self._off
        for i, o in enumerate(items):
            if i in off:
                continue
            t = time.perf_counter()
            single = obs.Observers([o])
            single.strict = self.strict
            real(single, event, *args)
            if single._off:
                off.add(i)
            spent[getattr(o, "name", type(o).__name__)] += time.perf_counter() - t
    obs.Observers.emit = emit
    return spent


def _run(cfg: dict, out: Path, log: bool) -> float:
    from modfl.session import train
    c = {k: dict(v) for k, v in cfg.items()}
    c["run"] = dict(c["run"], out=str(out), log=["tensorboard", "mlflow"] if log else [])
    t = time.perf_counter()
    train(c)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--toy-reps", type=int, default=3)
    ap.add_argument("--default", action="store_true", help="also the default job (about 10 min)")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    print(f"uptime before: {_uptime()}")
    t = time.perf_counter()
    import torch.utils.tensorboard  # noqa: F401
    t_tb = time.perf_counter() - t
    t = time.perf_counter()
    import mlflow.tracking  # noqa: F401
    t_ml = time.perf_counter() - t
    print(f"first-use imports: torch.utils.tensorboard {t_tb:.2f} s, mlflow {t_ml:.2f} s (paid once per process, "
          "by the first logged run)")
    spent = _timed_observers()
    toy = {"run": {"rounds": 10, "clients": 4, "eval_every": 1, "threads": a.threads}, "model": {"name": "toy"},
           "strategy": {"name": "adaptive", "zeta": 2}, "task": {"samples_per_client": 64}}
    jobs = [("toy", toy, a.toy_reps)]
    if a.default:
        jobs.append(("default job", {"run": {"rounds": 12, "clients": 4, "threads": a.threads},
                                     "model": {"name": "economicgrasp"}, "strategy": {"name": "adaptive", "zeta": 2},
                                     "task": {"scenes_per_client": 5}}, 1))
    with tempfile.TemporaryDirectory() as tmp:
        for name, cfg, reps in jobs:
            _run(cfg, Path(tmp) / "warm", False)        # data generation, caches: outside the timing
            plain, logged, inside = [], [], []
            for i in range(reps):
                order = (False, True) if i % 2 == 0 else (True, False)
                for log in order:
                    spent.clear()
                    w = _run(cfg, Path(tmp) / ("logged" if log else f"plain-{name}-{i}"), log)
                    (logged if log else plain).append(w)
                    if log:
                        inside.append(spent.get("tensorboard", 0.0) + spent.get("mlflow", 0.0))
                        print(f"  {name} rep {i}: logged {w:.1f} s (tensorboard {spent.get('tensorboard', 0):.2f} s,"
                              f" mlflow {spent.get('mlflow', 0):.2f} s inside their events)", flush=True)
                    else:
                        print(f"  {name} rep {i}: plain {w:.1f} s", flush=True)
            mp, ml = sum(plain) / len(plain), sum(logged) / len(logged)
            print(f"{name}: plain {mp:.1f} s, logged {ml:.1f} s -> wall ratio {ml / mp:.3f}; time inside the loggers "
                  f"{sum(inside) / len(inside):.2f} s = {100 * sum(inside) / len(inside) / mp:.2f} % of the plain run"
                  + (f" (later runs of this process, imports already paid: "
                     f"{100 * sum(inside[1:]) / max(1, len(inside) - 1) / mp:.2f} %)" if len(inside) > 1 else ""))
    print(f"uptime after: {_uptime()}")
    print(f"threads {a.threads}, pid {os.getpid()}")


if __name__ == "__main__":
    main()
