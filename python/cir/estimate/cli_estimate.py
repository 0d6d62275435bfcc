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
    from .hypotheses import DEFAULT_HYPOTHESES

    add_dataset_arguments(parser)
    parser.add_argument("--detections", required=True, help="BOP default-detections JSON (COCO RLE masks)")
    parser.add_argument("--out", required=True, help="where to write the poses (BOP results CSV)")
    add_model_arguments(parser, preset_help="the refiner's speed / accuracy preset")
    parser.add_argument("--hypotheses", type=int, default=DEFAULT_HYPOTHESES,
                        help=f"rotations in the SO(3) grid before symmetry reduction (default {DEFAULT_HYPOTHESES})")
    parser.add_argument("--refine-top", type=int, default=4, help="hypotheses refined per detection (default 4)")
    parser.add_argument("--fine-top", type=int, default=1,
                        help="with a learned refiner: DIS refines the --refine-top hypotheses first, their render "
                             "agreement re-scores them and the learned model refines the best N (default 1); "
                             "0: the learned model refines them all")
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
        if value < low:
            return f"{name} must be {'at least 1' if low else '0 or more'}, got {value}"
    if not np.isfinite(args.min_score):
        return f"--min-score must be a finite number, got {args.min_score}"
    return None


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
        if args.refine_top > 0:
            refiner = make_refiner(objects, weights=args.weights, flow=args.flow, preset=args.preset,
                                   threads=args.threads or None, precision=args.precision, schedule=args.schedule)
        elif args.threads:
            import torch

            torch.set_num_threads(args.threads)
        funnel = {"fine_top": args.fine_top} if args.fine_top else {"coarse": None}
        estimator = Estimator(objects=objects, refiner=refiner, hypotheses=args.hypotheses,
                              refine_top=args.refine_top, **funnel)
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
