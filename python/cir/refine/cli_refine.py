"""``cir refine``: refine the poses of a BOP results CSV on a BOP dataset, writing the same format.

The arguments only: the work is :func:`cir.refine.dataset.refine_estimates`, run by the shared
dataset runner (:mod:`cir.dataset_run`: images in dataset order, partial results, ``--resume``,
``torchrun`` shards, the summary and the exit codes of :mod:`cir.io`).
"""
from __future__ import annotations

import argparse
import warnings

from ..dataset_run import dataset_order, run_command
from .cli_options import add_dataset_arguments, add_model_arguments, add_run_arguments
from .dataset import make_refiner, refine_estimates


def configure_parser(parser: argparse.ArgumentParser) -> None:
    add_dataset_arguments(parser)
    parser.add_argument("--init", required=True, help="initial poses, a BOP results CSV (any method's output)")
    parser.add_argument("--out", required=True, help="where to write the refined poses (BOP results CSV)")
    add_model_arguments(parser)
    parser.add_argument("--targets-only", action="store_true", help="only images listed in test_targets_bop19.json")
    parser.add_argument("--detections", metavar="DETS.json", default=None,
                        help="a detector's BOP default-detections JSON: each initial pose gets the visible mask of the "
                             "detection of its object whose box best overlaps its projected box (IoU >= 0.1), as the "
                             "crops' object mask (the authors' test does this); poses with none refine without one")
    parser.add_argument("--save-heatmaps", metavar="DIR", default=None,
                        help="with a learned model: write the last iteration's confidence maps per image as "
                             "DIR/SCENE_IMAGE.npz, for `cir viz --heatmaps DIR`")
    add_run_arguments(parser)


def _check_options(args: argparse.Namespace) -> str | None:
    """What is wrong with the output options, before any work; None if nothing."""
    from ..io import check_output_dir

    if args.save_heatmaps and args.flow == "dis":
        return "--save-heatmaps needs a learned model: DIS flow gives no confidence maps"
    if args.save_heatmaps:
        check_output_dir(args.save_heatmaps, "--save-heatmaps")
    return None


def run(args: argparse.Namespace) -> int:
    def prepare(info, say):
        from ..data.bop import BopDataset
        from ..data.objects import Objects
        from ..data.results import read_results

        ds = BopDataset(args.dataset, args.split, models=args.models)
        estimates = read_results(args.init)
        known = set(ds.obj_ids)
        objects = Objects(ds.load_objects(sorted({e.obj_id for e in estimates if e.obj_id in known})))
        refiner = make_refiner(objects, weights=args.weights, flow=args.flow, preset=args.preset,
                               threads=args.threads or None, precision=args.precision, schedule=args.schedule)
        detections = None
        if args.detections:
            from ..data.detections import by_image, read_detections

            size = ds.image_size  # (width, height) from camera.json, when there is one
            detections = by_image(read_detections(args.detections, obj_ids=ds.obj_ids,
                                                  image_size=None if size is None else (size[1], size[0])))

        def work(done, sink, critical, say):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # each warning is reported already, with its image
                return refine_estimates(ds, estimates, refiner, mode=args.mode, targets_only=args.targets_only,
                                        progress=not args.quiet and info.is_main, source=args.init,
                                        heatmaps=args.save_heatmaps, done=done, sink=sink, critical=critical,
                                        detections=detections, report=say, unknown_images=info.is_main)

        return dataset_order(ds, {(e.scene_id, e.im_id) for e in estimates}), work

    def describe(run) -> str:
        return f"refined {run.objects} pose(s) in {run.images} image(s), {run.skipped} row(s) skipped"

    return run_command("cir refine", out=args.out, resume=args.resume, prepare=prepare, describe=describe,
                       check=lambda: _check_options(args))
