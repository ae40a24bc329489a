"""PNG plots of a report (headless matplotlib): metric vs cumulative communication (the paper's Fig. 5), module-wise
S_m over rounds (Fig. 3), the modules the two-phase methods trained in phase 2 per round, and loss curves."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from modfl.reporting.report import GB, Report, curve  # noqa: E402
from modfl.reporting.frontier import plot_frontier  # noqa: E402
from modfl.reporting.runload import RunRecord  # noqa: E402


def _colors(methods):
    cmap = plt.get_cmap("tab10" if len(methods) <= 10 else "tab20")
    return {m: cmap(i % cmap.N) for i, m in enumerate(methods)}


def _modules(runs: list[RunRecord]) -> list[str]:
    out: list[str] = []
    for r in runs:
        for m in r.modules:
            if m not in out:
                out.append(m)
    return out


def plot_metric_vs_comm(groups: dict[str, list[RunRecord]], rep: Report, path: Path) -> Path:
    key = f"{rep.headline_split}/{rep.metric}"
    col = _colors(list(groups))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for m, rs in groups.items():
        for i, r in enumerate(rs):
            pts = curve(r, key)
            if pts and r.bytes_total == 0:
                # nothing sent (iso): its final value holds at every budget, a level rather than a curve
                ax.axhline(pts[-1][1], color=col[m], linestyle=":", alpha=0.8, label=f"{m} (0 GB)" if i == 0 else None)
            elif pts:
                ax.plot([b / GB for b, _ in pts], [v for _, v in pts], marker=".", color=col[m], alpha=0.8,
                        label=m if i == 0 else None)
    if rep.budget_bytes is not None:
        ax.axvline(rep.budget_bytes / GB, color="grey", linestyle="--", linewidth=1,
                   label=f"budget {rep.budget_bytes / GB:.4g} GB")
    ax.set_xlabel("cumulative communication (GB)")
    ax.set_ylabel(f"{rep.headline_split} {rep.metric}")
    ax.set_title(f"{rep.headline_split} {rep.metric} vs communication (one line per seed)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_similarity(groups: dict[str, list[RunRecord]], path: Path) -> Path | None:
    """Per method with S_m: the full-model phase's S_m per module and round, mean over seeds."""
    with_sim = {m: rs for m, rs in groups.items() if any(p.similarity for r in rs for p in r.phases)}
    if not with_sim:
        return None
    fig, axes = plt.subplots(1, len(with_sim), figsize=(4.5 * len(with_sim), 3.8), squeeze=False, sharey=True)
    for ax, (m, rs) in zip(axes[0], with_sim.items()):
        mods = _modules(rs)
        for mod in mods:
            per_round: dict[int, list[float]] = {}
            for r in rs:
                firsts: dict[int, float] = {}
                for p in r.phases:
                    # the first phase of a round with S_m for this module: the full-model phase of two-phase methods
                    if mod in p.similarity and p.round not in firsts:
                        firsts[p.round] = p.similarity[mod]
                for rnd, v in firsts.items():
                    per_round.setdefault(rnd, []).append(v)
            if per_round:
                xs = sorted(per_round)
                ax.plot(xs, [float(np.mean(per_round[x])) for x in xs], marker="o", markersize=3, label=mod)
        ax.set_title(f"{m}: S_m (mean of {len(rs)} seed(s))")
        ax.set_xlabel("round")
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("module similarity S_m")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_selection(groups: dict[str, list[RunRecord]], path: Path) -> Path | None:
    """Two-phase methods: share of seeds whose phase 2 trained each module, per round."""
    picked = {}
    for m, rs in groups.items():
        mods = _modules(rs)
        rounds = sorted({p.round for r in rs for p in r.phases})
        grid = np.zeros((len(mods), len(rounds)))
        any_partial = False
        for r in rs:
            for p in r.phases:
                if p.phase != "full" and p.trained and len(p.trained) < len(mods):
                    any_partial = True
                    for mod in p.trained:
                        if mod in mods:
                            grid[mods.index(mod), rounds.index(p.round)] += 1.0 / len(rs)
        if any_partial:
            picked[m] = (mods, rounds, grid)
    if not picked:
        return None
    fig, axes = plt.subplots(len(picked), 1, figsize=(8, 1.2 + 0.35 * sum(len(v[0]) for v in picked.values())),
                             squeeze=False)
    for ax, (m, (mods, rounds, grid)) in zip(axes[:, 0], picked.items()):
        im = ax.imshow(grid, aspect="auto", cmap="Greens", vmin=0, vmax=1, interpolation="nearest")
        ax.set_yticks(range(len(mods)), mods, fontsize=7)
        ax.set_xticks(range(len(rounds)), [str(x) for x in rounds], fontsize=6)
        ax.set_title(f"{m}: modules trained in phase 2 (share of seeds)", fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.03)
    axes[-1][0].set_xlabel("round")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_loss(groups: dict[str, list[RunRecord]], path: Path) -> Path | None:
    col = _colors(list(groups))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    drawn = False
    for m, rs in groups.items():
        names = list(dict.fromkeys(p.phase for r in rs for p in r.phases))
        for ni, name in enumerate(names):
            per_round: dict[int, list[float]] = {}
            for r in rs:
                for p in r.phases:
                    if p.phase == name and p.loss is not None and p.loss == p.loss:
                        per_round.setdefault(p.round, []).append(float(p.loss))
            if per_round:
                xs = sorted(per_round)
                ax.plot(xs, [float(np.mean(per_round[x])) for x in xs], color=col[m],
                        linestyle=("-", "--", ":", "-.")[ni % 4], label=f"{m} ({name})")
                drawn = True
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xlabel("round")
    ax.set_ylabel("training loss (sample-weighted over clients, mean over seeds)")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report_plots(groups: dict[str, list[RunRecord]], rep: Report, out_dir: Path) -> list[Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    done = [plot_metric_vs_comm(groups, rep, out_dir / "metric_vs_comm.png"),
            plot_similarity(groups, out_dir / "similarity.png"),
            plot_selection(groups, out_dir / "selection.png"),
            plot_loss(groups, out_dir / "loss.png"),
            plot_frontier(rep, out_dir / "frontier.png")]
    return [p for p in done if p is not None]
