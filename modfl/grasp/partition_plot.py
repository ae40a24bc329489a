"""The per-client object histogram of a partition (`modfl data clients`): one bar chart per client (a heat map past
eight clients), headless matplotlib."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from modfl.grasp.partition import object_histograms, object_skew


def plot_client_objects(clients: Sequence[Sequence[int]], scene_objects: Mapping[int, Sequence[int]], path: Path,
                        title: str = "") -> Path:
    """Write the plot of how many of each client's scenes hold each object; returns `path`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    objs, h = object_histograms(clients, scene_objects)
    skew = object_skew(clients, scene_objects)
    n = len(clients)
    if n <= 8:
        fig, axes = plt.subplots(n, 1, figsize=(max(6.0, 0.22 * len(objs) + 2), 1.3 * n + 1), sharex=True,
                                 squeeze=False)
        for c, ax in enumerate(axes[:, 0]):
            ax.bar(np.arange(len(objs)), h[c], color=plt.get_cmap("tab10")(c % 10))
            ax.set_ylabel(f"client {c}", rotation=0, ha="right", va="center", fontsize=8)
            ax.set_ylim(0, max(1, h.max()))
        axes[-1, 0].set_xticks(np.arange(len(objs)), [str(o) for o in objs], fontsize=6, rotation=90)
        axes[-1, 0].set_xlabel("object id (bar: the client's scenes that hold it)")
    else:
        fig, ax = plt.subplots(figsize=(max(6.0, 0.22 * len(objs) + 2), 0.25 * n + 1.5))
        im = ax.imshow(h, aspect="auto", cmap="viridis", interpolation="nearest")
        ax.set_xticks(np.arange(len(objs)), [str(o) for o in objs], fontsize=6, rotation=90)
        ax.set_xlabel("object id")
        ax.set_ylabel("client")
        fig.colorbar(im, ax=ax, label="scenes holding the object")
    fig.suptitle(f"{title}  object skew {skew:.3f} (0: every client alike; max {1 - 1 / n:.2f})".strip(), fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
