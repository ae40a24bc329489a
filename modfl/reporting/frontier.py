"""The AP-per-byte frontier of a report: which methods no other method beats on both communication and the headline
metric (docs/experiments.md, "The frontier").

A method is on the frontier when no other method has a mean communication at most its own and a mean final headline
metric at least its own, one of the two strictly. Means over seeds; the seed spread is shown beside the points, since
a method just off the frontier may not be beaten beyond the spread.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence


def pareto_front(points: Sequence[tuple[str, float, float]]) -> list[str]:
    """Names of the non-dominated (name, cost, value) points (lower cost, higher value), in ascending cost."""
    ok = [(n, c, v) for n, c, v in points if c == c and v == v]
    front = [(n, c, v) for n, c, v in ok
             if not any(c2 <= c and v2 >= v and (c2 < c or v2 > v) for _, c2, v2 in ok)]
    return [n for n, _, _ in sorted(front, key=lambda p: (p[1], -p[2]))]


def report_front(rep) -> list[str]:
    """The report's frontier: final headline metric against mean communication (GB)."""
    return pareto_front([(r.method, r.gb[0], r.splits[rep.headline_split][0]) for r in rep.rows])


def plot_frontier(rep, path: Path) -> Path | None:
    """Final headline metric (mean ± std over seeds) against communication (mean ± std), the frontier joined."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = [r for r in rep.rows if r.splits[rep.headline_split][0] == r.splits[rep.headline_split][0]]
    if not rows:
        return None
    front = set(rep.frontier)
    fig, ax = plt.subplots(figsize=(7, 4.8))
    for r in rows:
        (v, vs), (g, gs) = r.splits[rep.headline_split], r.gb
        on = r.method in front
        ax.errorbar([g], [v], xerr=[gs or 0], yerr=[vs or 0], fmt="o" if on else "s", ms=6,
                    color="tab:red" if on else "tab:grey", capsize=3, alpha=0.9)
        ax.annotate(r.method, (g, v), textcoords="offset points", xytext=(5, 4), fontsize=8)
    pts = sorted(((r.gb[0], r.splits[rep.headline_split][0]) for r in rows if r.method in front))
    if len(pts) > 1:
        ax.step([p[0] for p in pts], [p[1] for p in pts], where="post", color="tab:red", alpha=0.5,
                label="frontier")
        ax.legend(fontsize=8)
    ax.set_xscale("log")
    ax.set_xlabel("communication per run (GB, log scale; mean ± std over seeds)")
    ax.set_ylabel(f"final {rep.headline_split} {rep.metric}")
    ax.set_title(f"{rep.headline_split} {rep.metric} against bytes: frontier in red")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
