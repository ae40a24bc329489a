"""Plots of a run (headless matplotlib): module similarity per round, metric vs communication, bytes per round."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from modfl.core.ledger import CommLedger  # noqa: E402
from modfl.core.observer import Observer, RunEnd  # noqa: E402
from modfl.core.plugins import ObserverSpec  # noqa: E402


def write_plots(run_dir: Path, lines: list[dict], ledger: CommLedger, modules: Sequence[str], metric: str) -> list[Path]:
    pdir = Path(run_dir) / "plots"
    pdir.mkdir(exist_ok=True)
    written = []
    sims = [ln for ln in lines if ln.get("type") == "phase" and ln.get("similarity")]
    if sims:
        fig, ax = plt.subplots(figsize=(6, 4))
        for m in modules:
            # an undefined S_m (None: the module did not move) leaves a gap in its line
            pts = [(ln["round"], ln["similarity"][m] if ln["similarity"][m] is not None else float("nan"))
                   for ln in sims if m in ln["similarity"]]
            if pts:
                ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=m)
        ax.set_xlabel("round")
        ax.set_ylabel("module similarity S_m")
        ax.set_title("cosine similarity of client updates to the global update")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        written.append(_save(fig, pdir / "similarity.png"))
    evals = [ln for ln in lines if ln.get("type") == "eval"]
    keys = [k for k in (evals[0] if evals else {}) if k.endswith("/" + metric)]
    if evals and keys:
        fig, ax = plt.subplots(figsize=(6, 4))
        for k in keys:
            ax.plot([ln["bytes_cum"] / 1e9 for ln in evals], [ln[k] for ln in evals], marker="o", label=k)
        ax.set_xlabel("communication (GB)")
        ax.set_ylabel(metric)
        ax.set_title(f"{metric} vs communication cost")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        written.append(_save(fig, pdir / "metric_vs_gb.png"))
    per = ledger.by("round", "module")
    if per:
        rounds = sorted({r for r, _ in per})
        fig, ax = plt.subplots(figsize=(6, 4))
        bottom = [0.0] * len(rounds)
        for m in modules:
            vals = [per.get((r, m), 0) / 1e6 for r in rounds]
            ax.bar(rounds, vals, bottom=bottom, label=m)
            bottom = [b + v for b, v in zip(bottom, vals)]
        ax.set_xlabel("round")
        ax.set_ylabel("MB moved (up + down)")
        ax.set_title("communication per round by module")
        ax.legend(fontsize=8)
        written.append(_save(fig, pdir / "bytes_per_round.png"))
    return written


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


class PlotWriter(Observer):
    """The run's plots, written when the run ends (every run has this observer first, so a logger that uploads the
    plots finds them)."""
    name = "plots"

    def run_end(self, end: RunEnd) -> None:
        if end.run_dir is not None:
            write_plots(end.run_dir, list(end.lines), end.ledger, end.modules, end.primary_metric)


PLUGIN = ObserverSpec(name="plots", description="the run's PNG plots in <run dir>/plots (always on)",
                      factory=PlotWriter)
