"""``cir plot-train LOG --out curves.png``: training loss, pose errors and validation AR of a run."""
from __future__ import annotations

import argparse
import csv
import os
import sys

import numpy as np

from .trainer import LOG, VAL_LOG


def read_csv(path: str) -> dict[str, np.ndarray]:
    """Columns of a numeric CSV log (empty cells are NaN)."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return {}
    def num(v):
        try:
            return float(v)
        except (TypeError, ValueError):
            return float("nan")
    return {k: np.array([num(r.get(k)) for r in rows]) for k in rows[0]}


def _smooth(y: np.ndarray, n: int) -> np.ndarray:
    if len(y) < 2 * n or n < 2:
        return y
    kernel = np.ones(n) / n
    return np.convolve(np.pad(y, (n // 2, n - 1 - n // 2), mode="edge"), kernel, mode="valid")


def resolve_logs(log: str) -> tuple[str, str | None]:
    """(log.csv, val.csv or None) from a run folder or a log.csv path."""
    path = os.path.join(log, LOG) if os.path.isdir(log) else log
    if not os.path.isfile(path):
        raise FileNotFoundError(f"plot-train: no training log at {path!r} (give a run folder or its {LOG})")
    val = os.path.join(os.path.dirname(path), VAL_LOG)
    return path, val if os.path.isfile(val) else None


def plot_training(log: str, out: str, *, smooth: int = 50) -> str:
    """Save a PNG with the loss, the final pose errors and (when logged) the validation AR against step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log_path, val_path = resolve_logs(log)
    train = read_csv(log_path)
    if "step" not in train or "loss" not in train:
        raise ValueError(f"plot-train: {log_path!r} has no step/loss columns (not a cir train log)")
    val = read_csv(val_path) if val_path else {}
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    step = train["step"]
    ax = axes[0]
    ax.plot(step, train["loss"], color="tab:blue", alpha=0.25, linewidth=0.8)
    ax.plot(step, _smooth(train["loss"], smooth), color="tab:blue", label=f"loss (mean of {smooth})")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_title("training loss")
    ax.legend()
    ax = axes[1]
    for key, label, colour in (("final_mm", "translation (mm)", "tab:red"), ("init_mm", "initial (mm)", "tab:gray")):
        if key in train:
            ax.plot(step, _smooth(train[key], smooth), color=colour, label=label)
    if "final_deg" in train:
        ax.plot(step, _smooth(train["final_deg"], smooth), color="tab:green", label="rotation (deg)")
    ax.set_xlabel("step")
    ax.set_title("pose error after the inner loop (training batches)")
    ax.legend()
    ax = axes[2]
    if val and "ar" in val:
        ax.plot(val["step"], val["ar"], "o-", color="tab:purple", label="refined")
        if "ar_init" in val:
            ax.plot(val["step"], val["ar_init"], "--", color="tab:gray", label="initial")
        ax.set_ylim(0, 1)
        ax.legend()
    else:
        ax.text(0.5, 0.5, "no validation log\n(cir train --val-dataset)", ha="center", va="center",
                transform=ax.transAxes)
    ax.set_xlabel("step")
    ax.set_title("validation average recall")
    fig.tight_layout()
    from ..io import save_figure

    try:
        save_figure(fig, out, dpi=110)
    finally:
        plt.close(fig)
    return out


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", help=f"a run folder of cir train, or its {LOG} ({VAL_LOG} beside it is used too)")
    parser.add_argument("--out", required=True, help="PNG to write")
    parser.add_argument("--smooth", type=int, default=50, help="moving-average window in steps (default 50)")


def run(args: argparse.Namespace) -> int:
    if args.smooth < 1:
        print(f"cir plot-train: error: --smooth must be >= 1, got {args.smooth}", file=sys.stderr)
        return 2
    try:
        path = plot_training(args.log, args.out, smooth=args.smooth)
    except (ValueError, FileNotFoundError) as err:
        print(f"cir plot-train: error: {err}", file=sys.stderr)
        return 2
    print(f"cir plot-train: wrote {path}")
    return 0
