"""Recall against threshold, one panel per metric (``cir eval --plot``)."""
from __future__ import annotations

import os

import numpy as np

__all__ = ["plot_recall"]

_X_LABELS = {
    "vsd": "VSD threshold",
    "mssd": "MSSD threshold (fraction of the diameter)",
    "mspd": "MSPD threshold (px at 640 px width)",
}


def plot_recall(scores, path: str | os.PathLike) -> None:
    """Save a PNG of each metric's recall curve; VSD shows the mean over taus and each tau faintly."""
    import matplotlib

    matplotlib.use("Agg")  # files only, no display needed
    import matplotlib.pyplot as plt

    tables = scores.tables
    fig, axes = plt.subplots(1, len(tables), figsize=(4.2 * len(tables), 3.6), squeeze=False)
    for ax, (metric, table) in zip(axes[0], tables.items()):
        x = np.asarray(table.thresholds)
        if len(table.recall) > 1:
            for row in table.recall:
                ax.plot(x, row, color="tab:blue", alpha=0.2, linewidth=1)
        ax.plot(x, table.recall.mean(axis=0), marker="o", color="tab:blue",
                label=f"AR {table.average_recall:.3f}")
        ax.set_title(metric.upper())
        ax.set_xlabel(_X_LABELS.get(metric, "threshold"))
        ax.set_ylabel("recall")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right")
    fig.suptitle(f"BOP19 average recall {scores.average_recall:.3f}")
    fig.tight_layout()
    from cir.io import save_figure

    try:
        save_figure(fig, path, dpi=100)
    finally:
        plt.close(fig)
