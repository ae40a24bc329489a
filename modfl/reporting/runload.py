"""Reading run directories for reports and suites: the one place that knows the run directory's file format.

A run directory (`modfl/core/rundir.py`) holds `config.toml`, `metrics.jsonl` (one JSON line per phase and per
evaluation), `summary.json` (written when `modfl train` finishes), `ledger.csv` and checkpoints. Everything the
experiment runner and `modfl report` need from it goes through `load_run`, so a rename in the federation loop's output
is fixed here and nowhere else.

Split and metric names are the task's (`modfl.core.vocabulary`): a finished run records its task's vocabulary in
`summary.json`, read without importing the task; a run without one (unfinished, or written before it was recorded)
takes the vocabulary of the task its config names from that task's `TaskSpec`; and a run whose task is not installed
shows its splits in the order its metrics file reports them, with the first metric reported as the headline.
"""

from __future__ import annotations

import json
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from modfl.core.plugins import run_vocabulary
from modfl.core.vocabulary import Vocabulary
from modfl.errors import UserError

_SEED_DIR = re.compile(r"seed(\d+)")
STAGING = ".staging"   # prefix of the folders where the experiment runner lets `modfl train` create a run


@dataclass
class EvalPoint:
    round: int                 # -1: the untrained model
    bytes_cum: int             # cumulative bytes moved when it was evaluated
    values: dict[str, float]   # "<split>/<metric>" -> value (and "<split>/<metric>_std" for per-client means)


@dataclass
class PhasePoint:
    round: int
    phase: str
    trained: list[str]
    uploaded: list[str]
    similarity: dict[str, float]
    bytes_cum: int
    loss: float | None
    compute_s: float


@dataclass
class RunRecord:
    path: Path
    config: dict
    summary: dict | None
    evals: list[EvalPoint] = field(default_factory=list)
    phases: list[PhasePoint] = field(default_factory=list)
    method: str = ""
    seed: int = 0

    @property
    def finished(self) -> bool:
        return self.summary is not None

    @property
    def modules(self) -> list[str]:
        """Module names in partition order as far as the run shows them (the full-model phases upload all)."""
        best: list[str] = []
        for p in self.phases:
            if len(p.uploaded) > len(best):
                best = list(p.uploaded)
            for m in p.similarity:
                if m not in best:
                    best.append(m)
        return best

    @property
    def recorded_vocabulary(self) -> Vocabulary | None:
        """The task's vocabulary as the run recorded it in summary.json (None: unfinished, or an older run)."""
        return Vocabulary.from_json((self.summary or {}).get("vocabulary"))

    @property
    def vocabulary(self) -> Vocabulary | None:
        """The recorded vocabulary, else that of the task the config names (None when that task is unknown here)."""
        return run_vocabulary(self.summary, self.config)

    def splits_and_metric(self, metric: str | None = None,
                          vocabulary: Vocabulary | None = None) -> tuple[list[str], str]:
        """The run's evaluated splits with `metric` (default: the vocabulary's headline metric when the run reports
        it, else the first metric it reports), in the vocabulary's order (default: this run's)."""
        vocab = vocabulary or self.vocabulary or Vocabulary()
        keys = [k for e in self.evals for k in e.values if "/" in k and not k.endswith("_std")]
        metrics = list(dict.fromkeys(k.split("/", 1)[1] for k in keys))
        if metric is None:
            metric = vocab.metric if vocab.metric in metrics else (metrics[0] if metrics else "")
        splits = [k.split("/", 1)[0] for k in keys if k.split("/", 1)[1] == metric]
        return vocab.order(splits), metric

    @property
    def compute_s_mean(self) -> float:
        """Cumulative local-training seconds per client, mean over clients (the paper's computation cost)."""
        if self.summary is not None and self.summary.get("compute_s_mean") is not None:
            return float(self.summary["compute_s_mean"])
        clients = max(1, int(self.config.get("run", {}).get("clients", 1)))
        return sum(p.compute_s for p in self.phases) / clients

    @property
    def bytes_total(self) -> int:
        if self.summary is not None and self.summary.get("bytes_total") is not None:
            return int(self.summary["bytes_total"])
        return max([p.bytes_cum for p in self.phases] + [0])

    @property
    def wall_s(self) -> float | None:
        return None if self.summary is None else self.summary.get("wall_s")


def runs_vocabulary(runs: list[RunRecord]) -> Vocabulary | None:
    """The vocabulary of a set of runs of one task: the first one recorded, else the first run's task's."""
    recorded = next((v for r in runs if (v := r.recorded_vocabulary) is not None), None)
    return recorded or next((v for r in runs if (v := r.vocabulary) is not None), None)


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except json.JSONDecodeError as e:
        raise UserError(f"{path} is not valid JSON ({e}); the run directory is damaged") from None


def load_run(path: Path, method: str | None = None, seed: int | None = None) -> RunRecord:
    """Parse one run directory. `method`/`seed` default to the suite layout (`<method>/seed<k>/`), then the config."""
    path = Path(path)
    cfg_path = path / "config.toml"
    if not cfg_path.is_file():
        raise UserError(f"{path}: no config.toml; is this a modfl run directory?")
    try:
        config = tomllib.loads(cfg_path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"{cfg_path} is not valid TOML: {e}") from None
    summary = _read_json(path / "summary.json")
    rec = RunRecord(path=path, config=config, summary=summary)
    mpath = path / "metrics.jsonl"
    if mpath.exists():
        lines = mpath.read_text().splitlines()
        for i, ln in enumerate(lines):
            if not ln.strip():
                continue
            try:
                d = json.loads(ln)
            except json.JSONDecodeError:
                # a run killed mid-write leaves a torn last line; anything earlier is damage
                if i == len(lines) - 1:
                    break
                raise UserError(f"{mpath}: line {i + 1} is not JSON; the run directory is damaged") from None
            if d.get("type") == "eval":
                vals = {k: float(v) for k, v in d.items() if "/" in k and isinstance(v, (int, float))}
                rec.evals.append(EvalPoint(int(d["round"]), int(d.get("bytes_cum", 0)), vals))
            elif d.get("type") == "phase":
                rec.phases.append(PhasePoint(int(d["round"]), str(d.get("phase", "")), list(d.get("trained") or []),
                                             list(d.get("uploaded") or []), dict(d.get("similarity") or {}),
                                             int(d.get("bytes_cum", 0)), d.get("loss"), float(d.get("compute_s", 0.0))))
    if seed is None:
        m = _SEED_DIR.fullmatch(path.name)
        seed = int(m.group(1)) if m else int(config.get("run", {}).get("seed", 0))
    if method is None:
        if _SEED_DIR.fullmatch(path.name):
            method = path.parent.name
        elif summary and summary.get("strategy"):
            method = str(summary["strategy"])
        else:
            method = str(config.get("strategy", {}).get("name", "?"))
    rec.method, rec.seed = method, seed
    return rec


def find_runs(paths: list[Path]) -> list[RunRecord]:
    """Each path is a run directory, or a directory holding run directories at any depth (a suite's output)."""
    out: list[RunRecord] = []
    for p in paths:
        p = Path(p)
        if not p.is_dir():
            raise UserError(f"{p}: not a directory; give run directories or a suite output directory")
        if (p / "config.toml").is_file():
            out.append(load_run(p))
            continue
        # runs still in a suite's staging folder (running, or crashed before they were moved) are not results
        found = sorted(c.parent for c in p.rglob("config.toml") if (c.parent / "metrics.jsonl").exists()
                       and not any(part.startswith(STAGING) for part in c.relative_to(p).parts))
        if not found:
            raise UserError(f"{p}: holds no run directories (no config.toml with metrics.jsonl below it)")
        out.extend(load_run(f) for f in found)
    return out
