"""``cir eval``: BOP19 scores of a results CSV.

Example::

    cir eval --dataset /data/ycbv --results cir_ycbv-test.csv --out scores.json --plot recall.png
"""
from __future__ import annotations

import argparse
import json
import os
import sys

__all__ = ["configure_parser", "run"]


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, help="BOP dataset folder (camera.json, models*/, split folders)")
    parser.add_argument("--results", required=True, help="results CSV: scene_id,im_id,obj_id,score,R,t,time (t in mm)")
    parser.add_argument("--split", default="test", help="split folder (default: test)")
    parser.add_argument("--out", help="write the scores as JSON (keys of the toolkit's scores_bop19.json and more)")
    parser.add_argument("--plot", help="save a PNG of recall against threshold per metric")
    parser.add_argument("--models", help="models folder (default: models_eval if present, else models)")
    parser.add_argument("--metrics", default="vsd,mssd,mspd", help="comma-separated subset of vsd,mssd,mspd")
    parser.add_argument("--vsd-delta", type=float, default=None,
                        help="VSD visibility tolerance in mm (default: 5 for ITODD, else 15, as BOP19)")
    parser.add_argument("--device", default=None, help="torch device for MSSD/MSPD, e.g. cuda (default: cpu)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from .score import score_results
    from .settings import EvalSettings

    metrics = tuple(m.strip().lower() for m in args.metrics.split(",") if m.strip())
    delta = args.vsd_delta
    if delta is None:
        delta = 5.0 if os.path.basename(os.path.normpath(args.dataset)).lower().startswith("itodd") else 15.0
    try:
        settings = EvalSettings(vsd_delta=delta, metrics=metrics)
        scores = score_results(args.dataset, args.results, args.split, settings=settings, models=args.models,
                               progress=not args.no_progress, device=args.device)
    except (ValueError, FileNotFoundError, KeyError) as err:
        print(f"cir eval: error: {err}", file=sys.stderr)
        return 1
    print(format_table(scores))
    if args.out:
        parent = os.path.dirname(args.out)
        if parent:
            os.makedirs(parent, exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(scores.to_json(), f, indent=2)
        print(f"scores written to {args.out}")
    if args.plot:
        from .plot import plot_recall

        plot_recall(scores, args.plot)
        print(f"recall plot written to {args.plot}")
    return 0


def format_table(scores) -> str:
    """The summary table ``cir eval`` prints."""
    metrics = list(scores.tables)
    lines = [f"targets: {scores.targets_count}   estimates scored: {scores.estimates_scored}   "
             f"time per image: {scores.average_time_per_image:.3f} s" if scores.average_time_per_image >= 0 else
             f"targets: {scores.targets_count}   estimates scored: {scores.estimates_scored}   time per image: unknown"]
    header = f"{'object':>8} " + " ".join(f"{m.upper():>7}" for m in metrics) + f" {'AR':>7}"
    lines += [header, "-" * len(header)]
    for obj_id, ars in scores.per_object().items():
        lines.append(f"{obj_id:>8} " + " ".join(f"{ars[m]:7.4f}" for m in metrics) + f" {ars['average']:7.4f}")
    lines.append("-" * len(header))
    lines.append(f"{'all':>8} " + " ".join(f"{scores.average_recall_of(m):7.4f}" for m in metrics)
                 + f" {scores.average_recall:7.4f}")
    return "\n".join(lines)
