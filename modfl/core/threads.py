"""How many CPU threads a run uses, chosen so that a shared machine degrades gracefully.

Measured on the 2-core box (docs/BENCHMARKS.md, "Loaded machine"): beside one busy process an EconomicGrasp step
with 2 threads took 3-11x its quiet time, with 1 thread about its quiet time. The OpenMP wait policy does not fix that
(GOMP_SPINCOUNT from 1e4 to the default: the same 3-4x), and OMP_WAIT_POLICY=PASSIVE costs 4x on a quiet machine at 2
threads (every parallel region wakes sleeping workers), so modfl leaves the policy alone and picks the thread count:

- `threads = 0` (the default, "auto") uses the cores that are actually free: the CPUs this process may run on
  (`os.sched_getaffinity`) minus the other processes running right now (`/proc/stat` procs_running; `/proc/loadavg`
  only where /proc/stat cannot be read), never fewer than 1. The instant count, not the 1-minute load average: the
  average lags a minute behind a load that just started or stopped.
  A process counts only if it runs in at least 3/4 of the samples (the lower quartile of the counts): a busy
  process is runnable in all of them, whereas a short-lived one (a shell command, a cron job, `ps`) shows in a few.
  The median of 7 samples over ~0.1 s, used before, gave 1 thread on an idle 2-core box whenever such a process was
  caught in 4 of them. Sampling stops after 7 samples (~0.12 s) when they all agree, the usual case on a quiet or
  a steadily busy machine, and goes on to 25 (~0.5 s) when they do not.

Thread counts can change floating-point reduction order, so a run records the count it used and a resume of an
auto run reuses it (bitwise-exact resume).
"""

from __future__ import annotations

import os
import time
from typing import Callable, Sequence

def usable_cpus() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _procs_running() -> int | None:
    """Runnable processes besides this one (procs_running counts the reader itself); None when unreadable."""
    try:
        with open("/proc/stat", encoding="ascii") as f:
            for line in f:
                if line.startswith("procs_running"):
                    return int(line.split()[1]) - 1
    except (OSError, ValueError):
        return None
    return None


def others_from_samples(vals: Sequence[int]) -> float:
    """Processes present in at least 3/4 of the samples: the lower quartile of the counts (module docstring)."""
    return float(sorted(vals)[len(vals) // 4])


def _running_now(min_samples: int = 7, max_samples: int = 25, gap_s: float = 0.02,
                 read: Callable[[], int | None] = _procs_running,
                 sleep: Callable[[float], None] = time.sleep) -> float | None:
    """Other runnable processes, sampled until `min_samples` agree or `max_samples` are taken (`read`/`sleep`: tests)."""
    vals: list[int] = []
    for i in range(max_samples):
        v = read()
        if v is None:
            return None
        vals.append(v)
        if len(vals) >= min_samples and min(vals) == max(vals):
            break
        if i + 1 < max_samples:
            sleep(gap_s)
    return others_from_samples(vals)


def _load_1min() -> float | None:
    try:
        with open("/proc/loadavg", encoding="ascii") as f:
            return float(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def free_cores(cpus: int | None = None, running: float | None = None, load: float | None = None) -> int:
    """Cores not used by other processes (at least 1). The arguments override the measurements (tests)."""
    cpus = usable_cpus() if cpus is None else cpus
    other = _running_now() if running is None else running
    if other is None:
        other = (_load_1min() if load is None else load) or 0.0
    return max(1, min(cpus, int(round(cpus - other))))


def choose_threads(requested: int) -> int:
    """The thread count for a run: `requested` if > 0; else an explicit OMP_NUM_THREADS (the user's or a launcher's
    choice, e.g. Ray gives each Flower worker its CPU reservation); else the free cores. Honouring OMP_NUM_THREADS
    keeps runs that must be bitwise comparable (memory vs Flower, a rerun) on the same thread count."""
    if requested > 0:
        return requested
    env = os.environ.get("OMP_NUM_THREADS", "").strip()
    if env.isdigit() and int(env) > 0:
        return int(env)
    return free_cores()


def apply_threads(n: int) -> int:
    """Set torch's intra-op thread count; returns n. A run's client programs get the count on their command line
    (`modfl drop client --threads N`) or in their own config, never through an environment variable of modfl's."""
    import torch
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n
