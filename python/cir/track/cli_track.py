"""``cir track``: 6D poses through each scene of a BOP dataset, a scene being one sequence.

The arguments only: the work is :func:`cir.track.dataset.track_dataset`, run by the shared dataset
runner (:mod:`cir.dataset_run`) with whole scenes as its unit (shards, partial results, ``--resume``).
"""
from __future__ import annotations

import argparse

from ..dataset_run import dataset_order, run_command
from ..estimate.cli_estimate import parse_accept_score
from ..refine.cli_options import add_dataset_arguments, add_model_arguments, add_run_arguments
from .tracker import HOLD_UNSEEN, MOTIONS, REACQUIRE_SCHEDULES, parse_hold_unseen


def _hold(text: str) -> float | None:
    try:
        return parse_hold_unseen(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def configure_parser(parser: argparse.ArgumentParser) -> None:
    add_dataset_arguments(parser)
    parser.add_argument("--init", default=None, metavar="INIT.csv",
                        help="a BOP results CSV whose rows for each scene's first frame start its tracks "
                             "(default: the estimator on the first frame's --detections)")
    parser.add_argument("--detections", default=None, metavar="DETS.json",
                        help="a BOP default-detections JSON: lost objects are re-acquired from them (and, without "
                             "--init, the tracks start from them)")
    parser.add_argument("--out", required=True, help="BOP results CSV: one row per tracked object per frame")
    add_model_arguments(parser, preset_help="the refiner's preset (each frame refines one outer loop of it, "
                                            "3 views with depth, 7 without)")
    parser.add_argument("--motion", choices=[m for m in MOTIONS if m], default=None,
                        help="predict each object's pose from its last motion before refining")
    parser.add_argument("--hold-unseen", type=_hold, default=HOLD_UNSEEN, metavar="INFO|none",
                        help="an untextured object keeps its predicted pose along the motions its shape shows less "
                             f"than this (default {HOLD_UNSEEN}; none: off; docs/tracking.md)")
    parser.add_argument("--reacquire", choices=REACQUIRE_SCHEDULES, default="auto",
                        help="the estimator's refinement, for re-acquiring and for starting from --detections: "
                             "track the per-frame schedule, full the preset's whole schedule (slower), auto "
                             "(default) track for --flow dis, full for a learned model")
    parser.add_argument("--reacquire-score", default=None, metavar="S",
                        help="the estimator's score in [0, 1] a re-acquired pose, or a first-frame one from "
                             "--detections, needs (default: 0.25 with --reacquire full, 0 with track; "
                             "docs/tracking.md)")
    parser.add_argument("--second-refiner", choices=("auto", "none"), default="auto",
                        help="auto (default): beside a learned model, DIS flow also refines each object of an RGB-D "
                             "frame and the pose the measured depth supports more is kept; none: the model alone")
    add_run_arguments(parser, unit="scenes")


def _check_options(args: argparse.Namespace) -> str | None:
    if not args.init and not args.detections:
        return "give --init (the first frames' poses) or --detections (to start from the estimator), or both"
    if args.reacquire_score is not None:
        try:
            parse_accept_score(args.reacquire_score, "--reacquire-score", allow_none=False)
        except ValueError as err:
            return str(err)
    return None


def second_refiner(args: argparse.Namespace, objects) -> object | None:
    """The trackers' second refiner: DIS flow beside a learned model (``--second-refiner auto``), else none."""
    if args.second_refiner == "none" or args.flow:
        return None
    from ..refine.dataset import make_refiner

    return make_refiner(objects, flow="dis", threads=args.threads or None)


def run(args: argparse.Namespace) -> int:
    def prepare(info, say):
        from ..data.bop import BopDataset
        from ..data.objects import Objects
        from ..data.results import read_results
        from ..refine.dataset import make_refiner
        from .dataset import track_dataset
        from .tracker import Tracker

        ds = BopDataset(args.dataset, args.split, models=args.models)
        init = read_results(args.init) if args.init else None
        detections = None
        if args.detections:
            from ..data.detections import by_image, read_detections

            size = ds.image_size
            detections = by_image(read_detections(args.detections, obj_ids=ds.obj_ids,
                                                  image_size=None if size is None else (size[1], size[0])))
        objects = Objects(ds.load_objects())
        refiner = make_refiner(objects, weights=args.weights, flow=args.flow, preset=args.preset,
                               threads=args.threads or None, precision=args.precision)
        reacquire_score = (None if args.reacquire_score is None
                           else parse_accept_score(args.reacquire_score, "--reacquire-score", allow_none=False))
        schedule = None
        if args.schedule:
            from ..refine.presets import parse_overrides

            schedule = parse_overrides(args.schedule)  # changes to the tracker's per-frame defaults

        second = second_refiner(args, objects)  # made once: the scenes' trackers share its renderers

        def make_tracker():
            return Tracker(objects=objects, refiner=refiner, schedule=schedule, motion=args.motion,
                           reacquire_schedule=args.reacquire, hold_unseen=args.hold_unseen,
                           reacquire_score=reacquire_score, second_refiner=second)

        def work(done, sink, critical, say):
            return track_dataset(ds, make_tracker, init=init, detections=detections, mode=args.mode, report=say,
                                 progress=not args.quiet and info.is_main, done=done, sink=sink, critical=critical)

        return dataset_order(ds, ds.image_keys), work

    def describe(run) -> str:
        return f"tracked {run.objects} object-frame(s) in {run.images} scene(s), {run.skipped} frame(s) skipped"

    return run_command("cir track", out=args.out, resume=args.resume, prepare=prepare, describe=describe,
                       check=lambda: _check_options(args), by_scene=True)
