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
    parser.add_argument("--tracking", action="store_true",
                        help="also the tracking metrics, each scene a sequence: AUC of ADD and ADD-S over 0-10 cm "
                             "and the frames to recover after an object comes back into view (cir.eval.tracking)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _usage_problem(args: argparse.Namespace) -> str | None:
    """What is wrong with the options (output paths, device), found before any work; None if nothing."""
    from cir.io import OutputPathError, check_output_file

    try:
        if args.out:
            check_output_file(args.out, "--out")
        if args.plot:
            check_output_file(args.plot, "--plot")
    except OutputPathError as err:
        return str(err)
    if args.device is not None:
        import torch

        from ..io import NO_CUDA

        try:
            device = torch.device(args.device)
        except (RuntimeError, ValueError) as err:
            return f"--device {args.device!r}: {err}"
        if device.type == "cuda" and not torch.cuda.is_available():
            return f"--device {args.device}: {NO_CUDA}"
    return None


def run(args: argparse.Namespace) -> int:
    from cir.io import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, EXIT_PARTIAL, atomic_write, describe_error

    from cir.data.bop import BopDataset
    from cir.data.results import read_results

    from .score import default_models_folder, score_estimates
    from .settings import EvalSettings

    problem = _usage_problem(args)
    if problem:
        print(f"cir eval: error: {problem}", file=sys.stderr)
        return EXIT_FAILED
    metrics = tuple(m.strip().lower() for m in args.metrics.split(",") if m.strip())
    delta = args.vsd_delta
    if delta is None:
        delta = 5.0 if os.path.basename(os.path.normpath(args.dataset)).lower().startswith("itodd") else 15.0
    try:
        settings = EvalSettings(vsd_delta=delta, metrics=metrics)
        estimates = read_results(args.results, allow_empty=True)
        if not estimates:
            print(f"cir eval: {args.results}: no rows; every target counts as a miss", file=sys.stderr)
        dataset = BopDataset(args.dataset, args.split, models=args.models or default_models_folder(args.dataset))
        scores = score_estimates(dataset, estimates, settings=settings, progress=not args.no_progress,
                                 device=args.device)
        tracking = None
        if args.tracking:
            from .tracking import tracking_scores

            tracking = tracking_scores(dataset, estimates)
    except (ValueError, OSError, KeyError) as err:
        print(f"cir eval: error: {describe_error(err)}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("cir eval: interrupted; nothing written", file=sys.stderr)
        return EXIT_INTERRUPTED
    for message in scores.skipped:
        print(f"cir eval: {message}", file=sys.stderr)
    print(format_table(scores))
    if tracking is not None:
        print(format_tracking(tracking))
    try:  # a full disk or an I/O error leaves any previous file whole
        if args.out:
            out = scores.to_json()
            if tracking is not None:
                out["tracking"] = tracking.to_json()
            with atomic_write(args.out) as f:
                json.dump(out, f, indent=2)
            print(f"scores written to {args.out}")
        if args.plot:
            from .plot import plot_recall

            plot_recall(scores, args.plot)
            print(f"recall plot written to {args.plot}")
    except OSError as err:
        print(f"cir eval: error: could not write {err.filename or 'the output'}: {err.strerror or err}",
              file=sys.stderr)
        return EXIT_FAILED
    if scores.skipped:
        print(f"cir eval: {scores.estimates_scored} estimate(s) scored, {len(scores.skipped)} row(s) or image(s) "
              "skipped (above)", file=sys.stderr)
        return EXIT_PARTIAL
    return EXIT_OK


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


def format_tracking(tracking) -> str:
    """The tracking table ``cir eval --tracking`` prints (AUC x 100, as papers give it)."""
    lines = [f"tracking: {tracking.frames} object-frames, {tracking.missing} without an estimate",
             f"{'object':>8} {'ADD':>7} {'ADD-S':>7} {'frames':>7}", "-" * 32]
    for obj_id, row in tracking.per_object.items():
        mark = "  (symmetric)" if obj_id in tracking.symmetric else ""
        lines.append(f"{obj_id:>8} {100 * row['auc_add']:7.2f} {100 * row['auc_adds']:7.2f} {row['frames']:7d}{mark}")
    lines += ["-" * 32, f"{'all':>8} {100 * tracking.auc_add:7.2f} {100 * tracking.auc_adds:7.2f} {tracking.frames:7d}",
              f"ADD(-S) (ADD-S for the symmetric objects): {100 * tracking.auc_add_s:.2f}"]
    summary = tracking.to_json()
    if summary["returns"]:
        lines.append(f"returns into view: {summary['returns']}, recovered {summary['recovered']}, frames to recover: "
                     f"median {summary['frames_to_recover_median']}, max {summary['frames_to_recover_max']}")
    return "\n".join(lines)
