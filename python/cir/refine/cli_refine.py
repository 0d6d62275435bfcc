"""``cir refine``: refine the poses of a BOP results CSV on a BOP dataset, writing the same format.

Images are processed one at a time, in dataset order; all estimates of an image
refine together as one batch. Rows that cannot be refined (an image or object
missing from the dataset, a pose behind the camera or outside the image, an
image whose depth is empty or in the wrong units) are reported with their CSV
line and left out of the output; an error in one image (metadata, decoding,
refinement) skips that image alone. Results are appended to ``OUT.partial`` as
images finish and the file is renamed to ``OUT`` at the end; Ctrl-C (or SIGTERM)
keeps the partial file, and ``--resume`` continues from it. Exit codes: 0 all
done, 1 some rows skipped, 2 nothing done or a usage error, 130 interrupted. The ``time`` written for an
image is the initial estimate's time (when known) plus the refinement time.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable, ContextManager

import numpy as np

from ..distributed import ShardedResults, from_environment, leftover_problem, rank_reporter, run_sharded
from ..io import EXIT_FAILED, OutputPathError, RunSummary, check_output_file, check_output_dir, describe_error
from ..model.estimator import PRECISION_CHOICES
from .presets import PRESET_NAMES


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, help="BOP dataset folder (camera.json, models/, split folders)")
    parser.add_argument("--split", default="test", help="split folder (default: test)")
    parser.add_argument("--init", required=True, help="initial poses, a BOP results CSV (any method's output)")
    parser.add_argument("--out", required=True, help="where to write the refined poses (BOP results CSV)")
    parser.add_argument("--mode", choices=("rgbd", "rgb"), default="rgbd", help="use the depth images (rgbd) or not (rgb)")
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--weights", help="a learned model: a checkpoint file or a shipped model's name "
                                          "(default: the shipped small-synth)")
    source.add_argument("--flow", choices=("dis",), default=None, help="training-free DIS correspondences instead")
    parser.add_argument("--preset", choices=PRESET_NAMES, default="default", help="speed / accuracy trade-off")
    add_schedule_argument(parser)
    parser.add_argument("--targets-only", action="store_true", help="only images listed in test_targets_bop19.json")
    parser.add_argument("--detections", metavar="DETS.json", default=None,
                        help="a detector's BOP default-detections JSON: each initial pose gets the visible mask of the "
                             "detection of its object whose box best overlaps its projected box (IoU >= 0.1), as the "
                             "crops' object mask (the authors' test does this); poses with none refine without one")
    parser.add_argument("--models", default="models", help="models folder inside the dataset (default: models)")
    parser.add_argument("--threads", type=int, default=0,
                        help="torch CPU threads (default 0: torch's own setting, all cores; pass 1 on a machine "
                             "busy with other work, where OpenMP threads spin-waiting for a core slow BD-PnP down)")
    add_precision_argument(parser)
    parser.add_argument("--save-heatmaps", metavar="DIR", default=None,
                        help="with a learned model: write the last iteration's confidence maps per image as "
                             "DIR/SCENE_IMAGE.npz, for `cir viz --heatmaps DIR`")
    parser.add_argument("--resume", action="store_true",
                        help="continue an interrupted run from OUT.partial, skipping the images it holds")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def add_schedule_argument(parser: argparse.ArgumentParser) -> None:
    """``--set FIELD=VALUE``, shared by ``cir refine`` and ``cir estimate``."""
    parser.add_argument("--set", dest="schedule", action="append", default=[], metavar="FIELD=VALUE",
                        help="change one setting of the preset's schedule (cir.RefineConfig), in both modes; "
                             "repeatable, e.g. --set num_views=3 --set inner_loops=3x10 --set skip_mm=none")


def add_precision_argument(parser: argparse.ArgumentParser) -> None:
    """``--precision``, shared by ``cir refine`` and ``cir estimate``."""
    parser.add_argument("--precision", choices=PRECISION_CHOICES, default=None,
                        help="the learned network's convolution precision on the CPU: float32, bfloat16, mixed "
                             "(bfloat16 but the feature encoder; both faster only on CPUs with bfloat16 "
                             "instructions, see docs/refining.md) or auto (mixed where the CPU has them); default: the "
                             "model's own (auto for the shipped model, float32 for a checkpoint)")


def _stderr(msg: str) -> None:
    print(f"cir refine: {msg}", file=sys.stderr)


@dataclass
class DatasetRun:
    """What :func:`refine_estimates` did."""

    estimates: list  # refined PoseEstimate, in dataset order
    skipped: int = 0  # rows that could not be refined (each reported)
    images: int = 0  # images refined
    timings: dict[str, float] = field(default_factory=dict)  # summed seconds per stage
    objects: int = 0
    iterations: int = 0  # inner iterations run, summed over the objects
    summary: RunSummary = field(default_factory=RunSummary)  # images done, skip reasons, stalled objects


def refine_estimates(dataset: Any, estimates: list, refiner: Any, *, mode: str = "rgbd", targets_only: bool = False,
                     report: Callable[[str], None] = _stderr, progress: bool = True, source: str = "init",
                     heatmaps: str | None = None, done: set | None = None,
                     sink: Callable[[list], None] | None = None,
                     critical: Callable[[], ContextManager] = contextlib.nullcontext,
                     detections: dict | None = None, unknown_images: bool = True) -> DatasetRun:
    """Refine ``estimates`` (``PoseEstimate``, metres) on a ``BopDataset``, image by image.

    ``refiner.objects`` must hold every object named; rows that cannot be refined are passed to
    ``report`` and skipped, and any error in one image (its metadata, decoding, refinement) skips
    that image alone. ``source`` names the estimates' file in the messages. ``heatmaps``: a
    folder for each image's last confidence maps (:func:`cir.refine.viz.save_heatmaps`); only a
    learned model gives them, for other estimators the images are reported without a file.
    ``done``: (scene_id, im_id) to leave out (a resumed run's finished images). ``sink`` gets each
    image's refined estimates as soon as they are ready, inside a ``critical()`` block.
    ``detections``: ``{(scene_id, im_id): [Detection]}``; each pose is given the mask of its
    matching detection (:func:`cir.data.detections.match_detections`). Rows of images in ``done``
    are left alone unchecked; ``unknown_images=False`` leaves rows naming images the dataset does
    not have unreported too (a rank other than 0 under torchrun: rank 0 reports them).
    """
    from tqdm import tqdm

    from .validate import image_depth_units_problem

    objects = refiner.objects
    all_images = set(dataset.image_keys)
    image_set = set(all_images) - set(done or ())
    if targets_only:
        if dataset.targets is None:
            raise FileNotFoundError(f"targets_only needs {os.path.join(dataset.root, 'test_targets_bop19.json')}")
        image_set &= {(int(t["scene_id"]), int(t["im_id"])) for t in dataset.targets}
    run = DatasetRun([])

    def skip(message: str, rows: int = 1) -> None:
        report(message)
        run.skipped += rows
        run.summary.skip(message)

    by_image: dict[tuple[int, int], list] = {}
    for i, e in enumerate(estimates):
        where = f"{source}:{e.line}" if getattr(e, "line", None) else f"{source} entry {i}"
        key = (e.scene_id, e.im_id)
        if key not in all_images:
            if unknown_images:
                skip(f"{where}: scene {e.scene_id} image {e.im_id} is not in {dataset.split_path}; row skipped")
        elif key not in image_set:
            continue  # done already, another rank's, or not a target
        elif e.obj_id not in objects:
            skip(f"{where}: obj_id {e.obj_id} is not in {dataset.models_dir}/models_info.json "
                 f"(has {dataset.obj_ids}); row skipped")
        else:
            by_image.setdefault(key, []).append((where, e))
    order = [k for k in dataset.image_keys if k in by_image]  # dataset order
    bar = tqdm(order, desc="cir refine", unit="img", disable=not progress, file=sys.stderr)
    for scene_id, im_id in bar:
        rows = by_image[(scene_id, im_id)]
        where_im = f"scene {scene_id} image {im_id}"
        try:
            refined = _refine_image(dataset, scene_id, im_id, rows, refiner, mode, skip, report, heatmaps, run,
                                    image_depth_units_problem,
                                    None if detections is None else detections.get((scene_id, im_id), []))
        except Exception as err:  # one bad image never costs the others
            skip(f"{where_im}: {describe_error(err)}; its {len(rows)} row(s) skipped", len(rows))
            continue
        if not refined:
            continue
        if sink is not None:
            with critical():
                sink(refined)
        run.estimates.extend(refined)
        run.images += 1
        run.objects += len(refined)
        run.summary.done += 1
        bar.set_postfix(objects=len(refined), s_per_img=f"{refined[0].time:.2f}")
    return run


def _refine_image(dataset, scene_id, im_id, rows, refiner, mode, skip, report, heatmaps, run, depth_units_problem,
                  detections=None):
    """The refined ``PoseEstimate`` of one image's rows (problem rows reported and left out)."""
    from ..data.results import PoseEstimate
    from .validate import check_depth, pose_problem

    objects = refiner.objects
    start = time.perf_counter()
    where_im = f"scene {scene_id} image {im_id}"
    image = dataset.image(scene_id, im_id)
    rgb = image.rgb()
    depth = None
    if mode == "rgbd":
        if not image.has_depth:
            raise ValueError("no depth image (use --mode rgb)")
        depth = check_depth(image.depth(), rgb.shape[:2])
    K = np.asarray(image.K, dtype=np.float64)
    good = []
    for where, e in rows:
        problem = pose_problem(e.pose, K, rgb.shape[:2], np.asarray(objects[e.obj_id].points, np.float64))
        if problem:
            skip(f"{where}: {where_im}, obj_id {e.obj_id}: {problem}; row skipped")
        else:
            good.append((where, e))
    if depth is not None and good:
        problem = depth_units_problem(depth, [e.pose for _, e in good], K,
                                      [np.asarray(objects[e.obj_id].points, np.float64) for _, e in good])
        if problem:
            for where, e in good:
                skip(f"{where}: {where_im}, obj_id {e.obj_id}: {problem}; row skipped")
            return []
    if not good:
        return []
    masks = None if detections is None else _detection_masks(detections, good, objects, K, rgb.shape[:2], where_im,
                                                            report)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = refiner.refine(rgb, depth, K, [e.obj_id for _, e in good], np.stack([e.pose for _, e in good]),
                             masks=masks)
    for w in caught:  # reported with the image, and passed on to the caller's filters (the CLI ignores them)
        report(f"{where_im}: warning: {w.message}")
        warnings.warn(f"{where_im}: {w.message}", w.category, stacklevel=3)
    elapsed = time.perf_counter() - start
    times = {e.time for _, e in good}
    init_time = good[0][1].time if len(times) == 1 and good[0][1].time >= 0 else 0.0
    refined = [PoseEstimate(scene_id, im_id, e.obj_id, pose, float(score), float(init_time + elapsed))
               for (_, e), pose, score in zip(good, res.poses, res.scores)]
    stalled = getattr(res, "stalled", None)  # a per-object flag of newer refiners
    if stalled is not None:
        run.summary.stalled = (run.summary.stalled or []) + [
            f"{where}: {where_im}, obj_id {e.obj_id}" for (where, e), s in zip(good, stalled) if s]
    if heatmaps is not None:
        if res.confidence is None:
            report(f"{where_im}: the estimator gave no confidence maps; no heat map file written")
        else:
            from .viz import heatmap_path, save_heatmaps

            try:  # the refined poses stay, whatever happens to their side file
                save_heatmaps(heatmap_path(heatmaps, scene_id, im_id), [e.obj_id for _, e in good], res.poses,
                              res.confidence)
            except OSError as err:
                report(f"{where_im}: could not write its heat map file ({err}); poses kept")
    for k, v in res.timings.items():
        run.timings[k] = run.timings.get(k, 0.0) + v
    if getattr(res, "iterations", None) is not None:
        run.iterations += int(np.asarray(res.iterations).sum())
    return refined


def _detection_masks(detections, good, objects, K, size, where_im, report):
    """(M, H, W) masks for the rows ``good`` from the image's detections; all ones where none matches."""
    from ..data.crops import project_points
    from ..data.detections import match_detections

    boxes = []
    for _, e in good:
        uv = project_points(np.asarray(objects[e.obj_id].points, np.float64), K, e.pose[None])[0].numpy()
        boxes.append(np.concatenate([uv.min(0) - 0.5, uv.max(0) + 0.5]))
    matched = match_detections(detections, [e.obj_id for _, e in good], np.stack(boxes))
    masks = np.ones((len(good), *size), dtype=bool)
    for k, ((where, e), det) in enumerate(zip(good, matched)):
        if det is None:
            report(f"{where}: {where_im}, obj_id {e.obj_id}: no detection of it overlaps its pose's box; "
                   "refined without a mask")
        else:
            m = det.get_mask(size)
            if m is not None:  # a box-only detection leaves the mask all ones
                masks[k] = m
    return masks


def make_refiner(objects: Any, *, weights: str | None = None, flow: str | None = None, preset: str = "default",
                 threads: int | None = None, precision: str | None = None, schedule: list[str] | None = None):
    """The refiner of a dataset command; ``schedule``: ``--set`` items (ValueError naming a bad one)."""
    from .presets import parse_overrides
    from .refiner import Refiner

    changes = parse_overrides(schedule or ())
    # neither: the shipped default model
    refiner = Refiner(model=weights or flow, preset=preset, objects=objects, threads=threads, precision=precision)
    return refiner.configure(**changes) if changes else refiner


def _check_outputs(args: argparse.Namespace) -> str | None:
    """What is wrong with the output options, before any work; None if nothing."""
    if args.save_heatmaps and args.flow == "dis":
        return "--save-heatmaps needs a learned model: DIS flow gives no confidence maps"
    try:
        check_output_file(args.out, "--out")
        if args.save_heatmaps:
            check_output_dir(args.save_heatmaps, "--save-heatmaps")
    except OutputPathError as err:
        return str(err)
    return leftover_problem(args.out, from_environment(), args.resume)


def run(args: argparse.Namespace) -> int:
    from ..data.bop import BopDataset
    from ..data.objects import Objects
    from ..data.results import read_results

    try:
        info = from_environment()
    except ValueError as err:
        _stderr(f"error: {err}")
        return EXIT_FAILED
    say = rank_reporter(info, _stderr)
    problem = _check_outputs(args)
    if problem:
        say(f"error: {problem}")
        return EXIT_FAILED
    try:
        ds = BopDataset(args.dataset, args.split, models=args.models)
        estimates = read_results(args.init)
        known = set(ds.obj_ids)
        used = sorted({e.obj_id for e in estimates if e.obj_id in known})
        objects = Objects(ds.load_objects(used))
        refiner = make_refiner(objects, weights=args.weights, flow=args.flow, preset=args.preset,
                               threads=args.threads or None, precision=args.precision, schedule=args.schedule)
        detections = None
        if args.detections:
            from ..data.detections import by_image, read_detections

            size = ds.image_size  # (width, height) from camera.json, when there is one
            detections = by_image(read_detections(args.detections, obj_ids=ds.obj_ids,
                                                  image_size=None if size is None else (size[1], size[0])))
        out = ShardedResults(args.out, info, resume=args.resume)
    except (OSError, RuntimeError, ValueError, KeyError) as err:
        say(f"error: {describe_error(err)}")
        return EXIT_FAILED
    wanted = {(e.scene_id, e.im_id) for e in estimates}
    images = [k for k in ds.image_keys if k in wanted]  # with work, in dataset order: the shards and the merge

    def work(done, sink, critical):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # each warning is reported already, with its image
            return refine_estimates(ds, estimates, refiner, mode=args.mode, targets_only=args.targets_only,
                                    progress=not args.quiet and info.is_main, source=args.init,
                                    heatmaps=args.save_heatmaps, done=done, sink=sink, critical=critical,
                                    detections=detections, report=say, unknown_images=info.is_main)

    sharded = run_sharded(out, images, work, say,
                          tally=lambda r: (r.summary.done + len(out.results.done), len(r.summary.skipped)))
    if sharded.failed is not None:
        return sharded.exit_code(out, EXIT_FAILED)
    result = sharded.result
    summary = result.summary
    summary.done += len(out.results.done)
    result.summary.print(info.label("cir refine"))
    print(f"{info.label('cir refine')}: refined {result.objects} pose(s) in "
          f"{result.images} image(s), {result.skipped} row(s) skipped"
          + sharded.outcome(out))
    return sharded.exit_code(out, summary.exit_code())
