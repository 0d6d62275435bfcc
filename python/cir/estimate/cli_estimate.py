"""``cir estimate``: 6D poses from a BOP default-detections JSON on a BOP dataset, no initial pose.

The arguments only: the work is :func:`cir.estimate.dataset.estimate_dataset`, run by the shared
dataset runner (:mod:`cir.dataset_run`). It writes a BOP results CSV, one row per kept detection,
its score the estimator's final score. To pick detections it reads ``test_targets_bop19.json``
(or ``--targets``; ``--no-targets`` keeps every detection scoring ``--min-score`` or more).
"""
from __future__ import annotations

import argparse

import numpy as np

from ..dataset_run import dataset_order, run_command
from .dataset import estimate_dataset, load_targets


def configure_parser(parser: argparse.ArgumentParser) -> None:
    from ..refine.cli_options import add_dataset_arguments, add_model_arguments, add_run_arguments
    from .estimator import FUNNEL_ACCEPT, FUNNEL_KEEP
    from .hypotheses import DEFAULT_HYPOTHESES

    add_dataset_arguments(parser)
    parser.add_argument("--detections", required=True, help="BOP default-detections JSON (COCO RLE masks)")
    parser.add_argument("--out", required=True, help="where to write the poses (BOP results CSV)")
    add_model_arguments(parser, preset_help="the refiner's speed / accuracy preset")
    parser.add_argument("--hypotheses", type=int, default=DEFAULT_HYPOTHESES,
                        help=f"rotations in the SO(3) grid before symmetry reduction (default {DEFAULT_HYPOTHESES})")
    parser.add_argument("--refine-top", type=int, default=None,
                        help="hypotheses refined per detection (default 3 with a learned refiner, whose funnel "
                             "DIS refines them, 4 with DIS)")
    parser.add_argument("--fine-top", type=int, default=1,
                        help="with a learned refiner: DIS refines the --refine-top hypotheses first, their render "
                             "agreement re-scores them and the learned model refines the best N (default 1); "
                             "0: the learned model refines them all")
    parser.add_argument("--coarse-keep", default="auto", metavar="N",
                        help="in the funnel, DIS runs its first outer loop on every --refine-top hypothesis and its "
                             "others on the N best by render agreement; 'all': every loop on every hypothesis; "
                             f"'auto' (default): {'all' if FUNNEL_KEEP is None else FUNNEL_KEEP}")
    parser.add_argument("--accept-score", default=str(FUNNEL_ACCEPT), metavar="S",
                        help="in the funnel, a detection whose DIS result agrees with the image at least this well "
                             f"(0-1) keeps it and skips the learned model (default {FUNNEL_ACCEPT}); 'none': never")
    parser.add_argument("--fine-schedule", choices=("funnel", "refiner"), default="funnel",
                        help="in the funnel, the learned model's RGB-D schedule after DIS: 'funnel' (default: "
                             "cir.estimate.estimator.FUNNEL_SCHEDULE, fields given with --set excepted) or "
                             "'refiner' (its --preset / --set schedule as it is)")
    targets = parser.add_mutually_exclusive_group()
    targets.add_argument("--targets", default=None,
                         help="targets JSON (default: the dataset's test_targets_bop19.json when there is one): "
                              "keep the inst_count best detections per image and object")
    targets.add_argument("--no-targets", action="store_true", help="ignore any targets file")
    parser.add_argument("--min-score", type=float, default=0.0, help="drop detections scoring below this (default 0)")
    add_run_arguments(parser)


def _check_options(args: argparse.Namespace) -> str | None:
    for name, value, low in (("--hypotheses", args.hypotheses, 1), ("--refine-top", args.refine_top, 0),
                             ("--fine-top", args.fine_top, 0)):
        if value is not None and value < low:
            return f"{name} must be {'at least 1' if low else '0 or more'}, got {value}"
    try:
        parse_accept_score(args.accept_score)
        parse_coarse_keep(args.coarse_keep)
    except ValueError as err:
        return str(err)
    if not np.isfinite(args.min_score):
        return f"--min-score must be a finite number, got {args.min_score}"
    return None


def parse_accept_score(text: str, name: str = "--accept-score", allow_none: bool = True) -> float | None:
    """An acceptance threshold given as text: a number in [0, 1], or 'none' (None) where allowed.

    ValueError naming ``name`` and the text otherwise.
    """
    if allow_none and text.strip().lower() == "none":
        return None
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0.0 <= value <= 1.0:
        allowed = "a number in [0, 1] or 'none'" if allow_none else "a number in [0, 1]"
        raise ValueError(f"{name} must be {allowed}, got {text!r}")
    return value


def parse_coarse_keep(text: str) -> int | str | None:
    """``--coarse-keep``: an int >= 1, 'all' (None) or 'auto'; ValueError naming the option otherwise."""
    word = text.strip().lower()
    if word in ("all", "auto"):
        return None if word == "all" else "auto"
    if not word.isdigit() or int(word) < 1:
        raise ValueError(f"--coarse-keep must be an int >= 1, 'all' or 'auto', got {text!r}")
    return int(word)


def _fine_schedule(args: argparse.Namespace) -> dict | None:
    """The funnel's schedule for the learned model; the fields the user set with --set stay theirs."""
    from ..refine.presets import parse_overrides
    from .estimator import funnel_schedule

    return None if args.fine_schedule == "refiner" else funnel_schedule(parse_overrides(args.schedule or ()))


def run(args: argparse.Namespace) -> int:
    def prepare(info, say):
        from ..data.bop import BopDataset
        from ..data.detections import filter_detections, read_detections
        from ..data.objects import Objects
        from ..refine.dataset import make_refiner
        from .estimator import Estimator

        ds = BopDataset(args.dataset, args.split, models=args.models)
        size = ds.image_size  # (width, height) from camera.json, when there is one
        dets = read_detections(args.detections, obj_ids=ds.obj_ids,
                               image_size=None if size is None else (size[1], size[0]))
        targets = None
        if args.targets:
            targets = load_targets(args.targets)
        elif not args.no_targets and ds.targets is not None:
            targets = ds.targets
        kept = filter_detections(dets, targets=targets, min_score=args.min_score)
        objects = Objects(ds.load_objects(sorted({d.obj_id for d in kept})))
        refiner = None
        if args.refine_top != 0:
            refiner = make_refiner(objects, weights=args.weights, flow=args.flow, preset=args.preset,
                                   threads=args.threads or None, precision=args.precision, schedule=args.schedule)
        elif args.threads:
            import torch

            torch.set_num_threads(args.threads)
        funnel = {"fine_top": args.fine_top, "coarse_keep": parse_coarse_keep(args.coarse_keep)} if args.fine_top \
            else {"coarse": None}
        estimator = Estimator(objects=objects, refiner=refiner, hypotheses=args.hypotheses,
                              refine_top=args.refine_top, accept_score=parse_accept_score(args.accept_score),
                              fine_schedule=_fine_schedule(args), **funnel)
        say(f"{len(kept)} of {len(dets)} detection(s) kept" + (" (targets)" if targets is not None else "")
            + f", {len(estimator.grid)} rotation hypotheses")

        def work(done, sink, critical, say):
            return estimate_dataset(ds, kept, estimator, mode=args.mode, progress=not args.quiet and info.is_main,
                                    done=done, sink=sink, critical=critical, report=say,
                                    unknown_images=info.is_main)

        return dataset_order(ds, {(d.scene_id, d.im_id) for d in kept}), work

    def describe(run) -> str:
        per_image = np.mean(run.image_seconds) if run.image_seconds else 0.0
        stages = ", ".join(f"{k} {v / max(run.images, 1):.2f}" for k, v in run.timings.items() if k != "total")
        return (f"{len(run.estimates)} pose(s) in {run.images} image(s) ({per_image:.2f} s/image: {stages}), "
                f"{run.skipped_images} image(s) skipped")

    return run_command("cir estimate", out=args.out, resume=args.resume, prepare=prepare, describe=describe,
                       check=lambda: _check_options(args), nothing_to_do_ok=True)
