"""``cir estimate``: 6D poses from a BOP default-detections JSON on a BOP dataset, no initial pose.

Writes a BOP results CSV: one row per kept detection, its score the estimator's final score,
its ``time`` the wall time of its image (reading, hypotheses, scoring, refinement, final
scoring) plus the detector's time for that image from the JSON when given, the same for every
row of the image.

It reads nothing of the ground truth: images, ``scene_camera.json``, ``camera.json`` (image
size, optional), the models and, to pick detections, ``test_targets_bop19.json`` (or
``--targets``; ``--no-targets`` keeps every detection scoring ``--min-score`` or more).
A broken image (unreadable, no depth in RGB-D mode) is reported and skipped; the rest go on.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable, ContextManager

import numpy as np

from ..io import OutputPathError, check_output_file, describe_error


def configure_parser(parser: argparse.ArgumentParser) -> None:
    from ..refine.cli_refine import add_precision_argument, add_schedule_argument
    from ..refine.presets import PRESET_NAMES
    from .hypotheses import DEFAULT_HYPOTHESES

    parser.add_argument("--dataset", required=True, help="BOP dataset folder (camera.json, models/, split folders)")
    parser.add_argument("--split", default="test", help="split folder (default: test)")
    parser.add_argument("--detections", required=True, help="BOP default-detections JSON (COCO RLE masks)")
    parser.add_argument("--out", required=True, help="where to write the poses (BOP results CSV)")
    parser.add_argument("--mode", choices=("rgbd", "rgb"), default="rgbd", help="use the depth images (rgbd) or not (rgb)")
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--weights", help="a learned refiner: checkpoint file or shipped model name "
                                          "(default: the shipped small-synth)")
    source.add_argument("--flow", choices=("dis",), default=None, help="training-free DIS flow refiner instead")
    parser.add_argument("--preset", choices=PRESET_NAMES, default="default", help="the refiner's speed / accuracy preset")
    add_schedule_argument(parser)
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
    parser.add_argument("--models", default="models", help="models folder inside the dataset (default: models)")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (default 0: torch's own; 1 on a busy machine)")
    add_precision_argument(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--resume", action="store_true",
                        help="continue an interrupted run from OUT.partial, skipping the images it holds")


def _stderr(msg: str) -> None:
    print(f"cir estimate: {msg}", file=sys.stderr)


@dataclass
class EstimateRun:
    """What :func:`estimate_dataset` did."""

    estimates: list  # PoseEstimate, dataset order
    images: int = 0
    skipped_images: int = 0
    skipped_detections: int = 0
    timings: dict[str, float] = field(default_factory=dict)  # summed seconds per stage
    image_seconds: list = field(default_factory=list)  # wall seconds per estimated image
    outputs: dict = field(default_factory=dict)  # (scene_id, im_id) -> EstimateOutput (keep_outputs=True)


def _image(dataset: Any, scene_id: int, im_id: int):
    """A BopImage with no instances: reads scene_camera.json and the pixels, never scene_gt*."""
    from ..data.bop import BopImage

    scene = dataset.scene(scene_id)
    K, depth_scale = scene.camera_of(im_id)
    return BopImage(scene, im_id, K, depth_scale, [])


def load_targets(path: str) -> list[dict]:
    from ..data.bop import load_json, require

    raw = load_json(path)
    if not isinstance(raw, list):
        raise ValueError(f"{path}: expected a list of targets, got {type(raw).__name__}")
    for i, t in enumerate(raw):
        for key in ("scene_id", "im_id", "obj_id"):
            v = require(t, key, f"{path}, entry {i}")
            if isinstance(v, bool) or not isinstance(v, int):
                raise ValueError(f"{path}, entry {i}: {key!r} must be an integer, got {v!r}")
    return raw


def estimate_dataset(dataset: Any, detections: list, estimator: Any, *, mode: str = "rgbd",
                     report: Callable[[str], None] = _stderr, progress: bool = True,
                     keep_outputs: bool = False, done: set | None = None,
                     sink: Callable[[list], None] | None = None,
                     critical: Callable[[], ContextManager] = contextlib.nullcontext,
                     unknown_images: bool = True) -> EstimateRun:
    """Estimate poses for ``detections`` (already filtered) on a BopDataset, image by image.

    ``done``: (scene_id, im_id) to leave out (a resumed run's finished images). ``sink`` gets each
    image's estimates as soon as they are ready, inside a ``critical()`` block (see ``cir.io``).
    ``unknown_images=False``: detections of images the dataset lacks go unreported (ranks other than 0).
    """
    from tqdm import tqdm

    from ..data.results import PoseEstimate
    from ..refine.validate import check_depth
    from ..data.detections import by_image

    run = EstimateRun([])
    all_images = set(dataset.image_keys)
    groups = by_image(detections)
    for key in sorted(set(groups) - all_images) if unknown_images else ():
        report(f"{groups[key][0].where}: scene {key[0]} image {key[1]} is not in {dataset.split_path}; "
               f"its {len(groups[key])} detection(s) skipped")
        run.skipped_detections += len(groups[key])
    order = [k for k in dataset.image_keys if k in groups and k not in (done or ())]
    bar = tqdm(order, desc="cir estimate", unit="img", disable=not progress, file=sys.stderr)
    for scene_id, im_id in bar:
        start = time.perf_counter()
        dets = groups[(scene_id, im_id)]
        where_im = f"scene {scene_id} image {im_id}"
        try:
            image = _image(dataset, scene_id, im_id)
            rgb = image.rgb()
            depth = None
            if mode == "rgbd":
                if not image.has_depth():
                    raise ValueError("no depth image (use --mode rgb)")
                depth = check_depth(image.depth(), rgb.shape[:2])
        except (OSError, ValueError, KeyError) as err:
            report(f"{where_im}: {err}; its {len(dets)} detection(s) skipped")
            run.skipped_images += 1
            run.skipped_detections += len(dets)
            continue
        try:
            out = estimator.estimate(rgb, depth, image.K, dets)
        except Exception as err:  # one bad image never costs the others (Ctrl-C is not an Exception)
            report(f"{where_im}: {describe_error(err)}; its {len(dets)} detection(s) skipped")
            run.skipped_images += 1
            run.skipped_detections += len(dets)
            continue
        elapsed = time.perf_counter() - start
        det_times = [d.time for d in dets if d.time is not None and d.time >= 0]
        total = elapsed + (max(det_times) if det_times else 0.0)
        rows = [PoseEstimate(scene_id, im_id, det.obj_id, pose, float(score), float(total))
                for det, pose, score in zip(dets, out.poses, out.scores)]
        if sink is not None:
            with critical():
                sink(rows)
        run.estimates.extend(rows)
        for k, v in out.timings.items():
            run.timings[k] = run.timings.get(k, 0.0) + v
        run.images += 1
        run.image_seconds.append(elapsed)
        if keep_outputs:
            run.outputs[(scene_id, im_id)] = out
        bar.set_postfix(detections=len(dets), s_per_img=f"{elapsed:.2f}")
    return run


def run(args: argparse.Namespace) -> int:
    from ..data.bop import BopDataset
    from ..data.objects import Objects
    from ..distributed import ShardedResults, from_environment, leftover_problem, rank_reporter, run_sharded
    from ..refine.cli_refine import make_refiner
    from ..data.detections import filter_detections, read_detections
    from .estimator import Estimator

    try:
        info = from_environment()
    except ValueError as err:
        _stderr(f"error: {err}")
        return 2
    say = rank_reporter(info, _stderr)
    try:  # before any work: a bad --out fails in the first second, not after the last image
        check_output_file(args.out, "--out")
    except OutputPathError as err:
        say(f"error: {err}")
        return 2
    leftover = leftover_problem(args.out, info, args.resume)
    if leftover:
        say(f"error: {leftover}")
        return 2
    if args.hypotheses < 1:
        _stderr(f"error: --hypotheses must be at least 1, got {args.hypotheses}")
        return 2
    if args.refine_top < 0:
        _stderr(f"error: --refine-top must be 0 or more, got {args.refine_top}")
        return 2
    if args.fine_top < 0:
        _stderr(f"error: --fine-top must be 0 or more, got {args.fine_top}")
        return 2
    if not np.isfinite(args.min_score):
        _stderr(f"error: --min-score must be a finite number, got {args.min_score}")
        return 2
    try:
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
        used = sorted({d.obj_id for d in kept})
        objects = Objects(ds.load_objects(used))
        refiner = None
        if args.refine_top > 0:
            refiner = make_refiner(objects, weights=args.weights, flow=args.flow, preset=args.preset,
                                   threads=args.threads or None, precision=args.precision, schedule=args.schedule)
        elif args.threads:
            import torch

            torch.set_num_threads(args.threads)
        funnel = {"fine_top": args.fine_top} if args.fine_top else {"coarse": None}
        estimator = Estimator(objects=objects, refiner=refiner, hypotheses=args.hypotheses, refine_top=args.refine_top,
                              **funnel)
        if info.is_main:
            print(f"cir estimate: {len(kept)} of {len(dets)} detection(s) kept"
                  + (" (targets)" if targets is not None else "") + f", {len(estimator.grid)} rotation hypotheses",
                  file=sys.stderr)
        out = ShardedResults(args.out, info, resume=args.resume)
    except (OSError, RuntimeError, ValueError, KeyError) as err:
        say(f"error: {describe_error(err)}")
        return 2
    wanted = {(d.scene_id, d.im_id) for d in kept}
    images = [k for k in ds.image_keys if k in wanted]  # with work, in dataset order: the shards and the merge

    def work(done, sink, critical):
        return estimate_dataset(ds, kept, estimator, mode=args.mode, progress=not args.quiet and info.is_main,
                                done=done, sink=sink, critical=critical, report=say, unknown_images=info.is_main)

    skipped = lambda r: r.skipped_images + r.skipped_detections  # noqa: E731
    sharded = run_sharded(out, images, work, say, tally=lambda r: (len(r.estimates) + out.kept, skipped(r)))
    if sharded.failed is not None:
        return sharded.exit_code(out, 2)
    result = sharded.result
    per_image = np.mean(result.image_seconds) if result.image_seconds else 0.0
    stages = ", ".join(f"{k} {v / max(result.images, 1):.2f}" for k, v in result.timings.items() if k != "total")
    print(f"{info.label('cir estimate')}: {len(result.estimates)} pose(s) in "
          f"{result.images} image(s) ({per_image:.2f} s/image: {stages}), {result.skipped_images} image(s) skipped"
          + sharded.outcome(out))
    # the exit codes of every command (cir.io): 0 all done, 1 some skipped, 2 nothing done
    own = 2 if kept and not result.estimates and not out.kept else 1 if skipped(result) else 0
    return sharded.exit_code(out, own)
