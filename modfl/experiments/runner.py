"""Running a suite: one `modfl train` subprocess per (method, seed), resumable, with progress and an ETA.

Each run is the command a user would type (`python -m modfl.cli train --config ...`), in its own process, so a crash
or an out-of-memory kill of one run leaves the others and the suite intact. `modfl train` names its directory
`<date>-<name>`, so the run is created in `OUT/<method>/.staging-seed<k>/` and moved to `OUT/<method>/seed<k>/` when
the process ends (finished or not); a resumed run is continued in place with `modfl train --resume`.

States of a planned run, decided from what is on disk:
  new       nothing there yet                                   -> train
  done      summary.json present, the config matches, rounds complete (or the run stopped at its budget)  -> skip
  extend    done, but the suite now asks for more rounds / another eval_every or budget_gb  -> --resume with them
  resume    config.toml and a checkpoint but no summary.json (it crashed or was killed)    -> --resume
  restart   config.toml but no checkpoint (killed during its first round)               -> removed, trained anew
  mismatch  the directory was made with other settings                                 -> refused (one line)
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from modfl.core.interrupts import Terminated
from modfl.core.rundir import atomic_write_text
from modfl.core.runparams import RESUME_MUTABLE, RESUME_NOT_COMPARED, RUN_PARAM
from modfl.errors import ConfigError, UserError
from modfl.experiments.suite import PlannedRun, Suite, config_text
from modfl.reporting.runload import load_run

# the one resume rule (modfl.core.runparams): the [run] keys a resume may change that change what a run computes
# (the others - transport, device, threads, where the run lives - are never compared)
RESUMABLE = tuple(sorted(RESUME_MUTABLE - RESUME_NOT_COMPARED))
_FLAG = {k: RUN_PARAM[k].flag for k in RESUMABLE}
_NOT_COMPARED = {("run", k) for k in RESUME_NOT_COMPARED}


@dataclass
class RunStatus:
    run: PlannedRun
    state: str
    detail: str = ""
    changes: dict[str, Any] | None = None
    rounds_before: int = 0      # rounds a resumed run had completed (the ETA counts only the rounds trained now)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return float(a) == float(b)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def config_differences(wanted: dict, stored: dict) -> dict[tuple[str, str], tuple[Any, Any]]:
    """(section, key) -> (wanted, stored) for every key the suite sets that the run directory's config.toml
    records differently (keys the suite leaves to modfl's defaults are not compared)."""
    diff = {}
    for sec, vals in wanted.items():
        if sec == "log":
            continue        # the loggers' options never change what a run computes (a resume passes them on)
        for k, v in vals.items():
            if (sec, k) in _NOT_COMPARED or v is None:
                continue
            have = stored.get(sec, {}).get(k, None)
            if have is None and sec == "strategy" and k != "name":
                continue   # a nullable plugin parameter left unset is omitted from config.toml
            if not _same(v, have):
                diff[(sec, k)] = (v, have)
    return diff


def _recover_staging(run: PlannedRun) -> None:
    """A runner killed while `modfl train` ran leaves the run in staging: move it where it belongs."""
    st = run.staging
    if not st.is_dir():
        return
    made = [d for d in st.iterdir() if d.is_dir() and (d / "config.toml").exists()]
    if made and run.run_dir.exists():
        raise UserError(f"{run.run_dir} and {made[0]} both hold a run of {run.method} seed {run.seed}; "
                        "remove the one you do not want")
    if len(made) > 1:
        raise UserError(f"{st} holds {len(made)} runs; keep the one you want, move it to {run.run_dir}")
    if made:
        _move_run(made[0], run.run_dir)
    shutil.rmtree(st, ignore_errors=True)


def _move_run(src: Path, dst: Path) -> None:
    os.replace(src, dst)
    sp = dst / "summary.json"
    if sp.exists():
        # the summary names the directory the run was written in; keep it pointing at where the run now is
        s = json.loads(sp.read_text())
        s["run_dir"] = str(dst)
        atomic_write_text(sp, json.dumps(s, indent=1))


def classify(run: PlannedRun) -> RunStatus:
    _recover_staging(run)
    d = run.run_dir
    if not (d / "config.toml").exists():
        if d.exists() and any(d.iterdir()):
            raise UserError(f"{d} exists but is no run directory (no config.toml); remove it or use another --out")
        return RunStatus(run, "new")
    rec = load_run(d, run.method, run.seed)
    diff = config_differences(run.config, rec.config)
    fixed = {k: v for k, v in diff.items() if not (k[0] == "run" and k[1] in RESUMABLE)}
    if fixed:
        (sec, key), (want, have) = next(iter(fixed.items()))
        return RunStatus(run, "mismatch", f"{d} was made with [{sec}] {key} = {have!r}, the suite asks for {want!r}; "
                         "remove that directory or give another --out")
    changes = {k[1]: v[0] for k, v in diff.items()}
    if not rec.finished:
        if (d / "checkpoints" / "latest.json").exists():
            return RunStatus(run, "resume", "unfinished", changes, rounds_done(run))
        return RunStatus(run, "restart", "killed before its first checkpoint")
    if changes:
        return RunStatus(run, "extend", ", ".join(f"{k} -> {v}" for k, v in changes.items()), changes,
                         rounds_done(run))
    s = rec.summary or {}
    if s.get("rounds_completed", 0) < s.get("rounds_planned", 0) and not s.get("stopped"):
        return RunStatus(run, "resume", "summary shows fewer rounds than planned", {}, rounds_done(run))
    return RunStatus(run, "done")


def run_threads(threads: int | None, jobs: int) -> int:
    """Threads per run: --threads; else an OMP_NUM_THREADS the user set; else cores / jobs. It reaches each run as
    its `--threads` flag, the run's one thread-count channel (docs/architecture.md, "Threads")."""
    env = os.environ.get("OMP_NUM_THREADS", "").strip()
    return threads or (int(env) if env.isdigit() and int(env) > 0 else max(1, (os.cpu_count() or 1) // max(1, jobs)))


def train_command(st: RunStatus, threads: int | None = None) -> list[str]:
    """The `modfl train` command line of a run (with `--threads` when the suite chose a count)."""
    run = st.run
    base = [sys.executable, "-m", "modfl.cli", "train"] + (["--threads", str(threads)] if threads else [])
    if st.state in ("resume", "extend"):
        cmd = base + ["--resume", str(run.run_dir)]
        for k, v in (st.changes or {}).items():
            cmd += [_FLAG[k], str(v)]
        names = run.config["run"].get("log") or []
        if names:       # the suite's loggers, also for a run started before the suite logged
            cmd += ["--log", names if isinstance(names, str) else ",".join(names)]
            for k, v in (run.config.get("log") or {}).items():
                cmd += ["--" + k.replace("_", "-"), str(v)]
        return cmd + ["--json"]
    return base + ["--config", str(run.config_path), "--out", str(run.staging), "--name", run.run_dir.name, "--json"]


def rounds_done(run: PlannedRun) -> int:
    """Completed rounds of a run in progress (its phase lines), wherever it currently lives."""
    paths = [run.run_dir / "metrics.jsonl"] + sorted(run.staging.glob("*/metrics.jsonl"))
    for p in paths:
        if p.exists():
            try:
                rounds = {json.loads(ln)["round"] for ln in p.read_text().splitlines()
                          if ln.strip() and '"type": "phase"' in ln}
            except (json.JSONDecodeError, KeyError):
                continue     # a line being written
            return len(rounds)
    return 0


def planned_rounds(run: PlannedRun) -> int:
    return int(run.config["run"].get("rounds") or 0)


class Eta:
    """Remaining seconds from the wall time per round of the finished runs: per method where it has finished runs
    (two-phase rounds cost more than FedAvg's), else the mean over all finished runs."""

    def __init__(self, jobs: int = 1):
        self.per_method: dict[str, list[float]] = {}
        self.jobs = max(1, jobs)

    def add(self, method: str, wall_s: float | None, rounds: int) -> None:
        if wall_s and rounds > 0:
            self.per_method.setdefault(method, []).append(wall_s / rounds)

    def sec_per_round(self, method: str) -> float | None:
        if self.per_method.get(method):
            v = self.per_method[method]
            return sum(v) / len(v)
        allv = [x for v in self.per_method.values() for x in v]
        return sum(allv) / len(allv) if allv else None

    def remaining(self, work: Sequence[tuple[str, int]]) -> float | None:
        total = 0.0
        for method, rounds in work:
            spr = self.sec_per_round(method)
            if spr is None:
                return None
            total += spr * rounds
        return total / self.jobs


def fmt_duration(s: float | None) -> str:
    if s is None:
        return "unknown until a run finishes"
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{sec:02d}s"


def write_suite_files(suite: Suite, out: Path, runs: Sequence[PlannedRun]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "suite.toml", suite.path.read_text())
    atomic_write_text(out / "suite.json", json.dumps({
        "name": suite.name, "source": str(suite.path), "methods": [m.label for m in suite.methods],
        "seeds": list(suite.seeds)}, indent=1))
    for r in runs:
        r.run_dir.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(r.config_path, config_text(r, suite))


def validate_configs(runs: Sequence[PlannedRun], suite: Suite | None = None) -> None:
    """Resolve every generated config as `modfl train` will, so a typo fails before hours of training. With `suite`
    the configs are checked as they will be written, before anything is (a refused suite leaves no folder)."""
    import tomllib
    from modfl.session import resolve_config, resolve_config_dict
    for r in runs:
        try:
            if suite is not None:
                resolve_config_dict(tomllib.loads(config_text(r, suite)))
            else:
                resolve_config({}, {}, r.config_path)
        except UserError as e:
            raise ConfigError(f"method {r.method} seed {r.seed}: {e}") from None


@dataclass
class Outcome:
    run: PlannedRun
    state: str          # done (skipped), finished, failed
    rc: int = 0
    wall_s: float = 0.0
    log: Path | None = None


def execute(statuses: Sequence[RunStatus], *, jobs: int = 1, threads: int | None = None,
            on_update: Callable[[dict], None] | None = None, poll_s: float = 1.0) -> list[Outcome]:
    """Run every status that is not done, `jobs` at a time. on_update gets a progress dict after each poll."""
    eta = Eta(jobs)
    outcomes: list[Outcome] = []
    for st in statuses:
        if st.state == "done":
            rec = load_run(st.run.run_dir, st.run.method, st.run.seed)
            eta.add(st.run.method, rec.wall_s, int((rec.summary or {}).get("rounds_completed") or 0))
            outcomes.append(Outcome(st.run, "done"))
    todo = [st for st in statuses if st.state != "done"]
    bad = [st for st in todo if st.state == "mismatch"]
    if bad:
        raise UserError(bad[0].detail)
    total_rounds = sum(planned_rounds(st.run) for st in statuses)
    running: list[tuple[RunStatus, subprocess.Popen, float, Any, Path]] = []
    queue = list(todo)
    per_run = run_threads(threads, jobs)
    # modfl reads the count from --threads; the OpenMP variables only keep the other libraries' pools (open3d, BLAS)
    # within the same budget
    env = dict(os.environ, OMP_NUM_THREADS=str(per_run), MKL_NUM_THREADS=str(per_run))
    finished_rounds = sum(planned_rounds(o.run) for o in outcomes)
    try:
        _loop(queue, running, outcomes, eta, (env, per_run), jobs, finished_rounds, total_rounds, statuses,
              on_update, poll_s)
    except KeyboardInterrupt as e:
        # Ctrl-C reaches the children too (same process group) and `modfl train` stops at once; wait for them so no
        # run is moved while it still writes, then leave the staged runs for the next invocation to move and resume.
        # A SIGTERM was sent to this process only: pass it on, so the children checkpoint and stop now rather than
        # after the 60 s wait (a supervisor's grace period is often 10 s)
        if isinstance(e, Terminated):
            for _, p, _, _, _ in running:
                if p.poll() is None:
                    p.terminate()
        for _, p, _, fh, _ in running:
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.terminate()
                p.wait()
            fh.close()
        raise
    return outcomes


def _loop(queue, running, outcomes, eta, launch, jobs, finished_rounds, total_rounds, statuses, on_update, poll_s):
    env, threads = launch       # the children's environment, and the thread count each run gets as --threads
    while queue or running:
        while queue and len(running) < jobs:
            st = queue.pop(0)
            if st.state == "restart":
                shutil.rmtree(st.run.run_dir)
            st.run.staging.mkdir(parents=True, exist_ok=True)
            log = st.run.run_dir.parent / f"{st.run.run_dir.name}.log"
            fh = open(log, "a", encoding="utf-8")
            cmd = train_command(st, threads)
            fh.write(f"$ {' '.join(cmd)}\n")
            fh.flush()
            p = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env)
            running.append((st, p, time.perf_counter(), fh, log))
        still = []
        for st, p, t0, fh, log in running:
            rc = p.poll()
            if rc is None:
                still.append((st, p, t0, fh, log))
                continue
            fh.close()
            wall = time.perf_counter() - t0
            made = [d for d in st.run.staging.glob("*") if d.is_dir() and (d / "config.toml").exists()]
            if made:
                _move_run(made[0], st.run.run_dir)
            shutil.rmtree(st.run.staging, ignore_errors=True)
            ok = rc == 0 and (st.run.run_dir / "summary.json").exists()
            outcomes.append(Outcome(st.run, "finished" if ok else "failed", rc, wall, log))
            finished_rounds += planned_rounds(st.run)
            if ok:
                rec = load_run(st.run.run_dir, st.run.method, st.run.seed)
                # only the rounds this process trained count for the ETA (a resumed run did part of its work before)
                s = rec.summary or {}
                eta.add(st.run.method, wall, int(s.get("rounds_completed") or 0) - st.rounds_before)
        running[:] = still
        if on_update:
            in_flight = [(st.run, rounds_done(st.run)) for st, *_ in running]
            done_rounds = finished_rounds + sum(k for _, k in in_flight)
            left = [(st.run.method, planned_rounds(st.run)) for st in queue]
            left += [(r.method, max(0, planned_rounds(r) - k)) for r, k in in_flight]
            on_update({"total_rounds": total_rounds, "done_rounds": min(done_rounds, total_rounds),
                       "eta_s": eta.remaining(left), "running": [f"{r.method}/seed{r.seed} r{k}/{planned_rounds(r)}"
                                                                 for r, k in in_flight],
                       "runs_done": len(outcomes), "runs_total": len(statuses),
                       "failed": sum(o.state == "failed" for o in outcomes)})
        if running:
            time.sleep(poll_s)
