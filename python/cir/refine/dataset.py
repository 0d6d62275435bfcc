"""Refinement over a BOP dataset: the library behind ``cir refine`` (and ``cir demo``, validation).

:func:`refine_estimates` refines a list of initial estimates image by image through the shared
dataset runner (:mod:`cir.dataset_run`). Rows that cannot be refined (an image or object missing
from the dataset, a pose behind the camera or outside the image, an image whose depth is empty
or in the wrong units) are reported with their CSV line and left out; an error in one image
(metadata, decoding, refinement) skips that image alone. The ``time`` written for an image is
the initial estimate's time (when known) plus the refinement time.
"""
from __future__ import annotations

import contextlib
import os
import sys
import time
import warnings
from typing import Any, Callable, ContextManager

import numpy as np

from ..dataset_run import DatasetRun, run_images


def _stderr(msg: str) -> None:
    print(f"cir refine: {msg}", file=sys.stderr)


def image_arrays(image: Any, mode: str) -> tuple[np.ndarray, np.ndarray | None]:
    """(rgb, depth) of a ``BopImage`` for ``mode``: depth None for ``"rgb"``, checked metres for
    ``"rgbd"`` (a ValueError without a depth image), shared by the dataset commands."""
    from .validate import check_depth

    rgb = image.rgb()
    if mode != "rgbd":
        return rgb, None
    if not image.has_depth():
        raise ValueError("no depth image (use --mode rgb)")
    return rgb, check_depth(image.depth(), rgb.shape[:2])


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
    from .validate import image_depth_units_problem

    objects = refiner.objects
    all_images = set(dataset.image_keys)
    image_set = set(all_images) - set(done or ())
    if targets_only:
        if dataset.targets is None:
            raise FileNotFoundError(f"targets_only needs {os.path.join(dataset.root, 'test_targets_bop19.json')}")
        image_set &= {(int(t["scene_id"]), int(t["im_id"])) for t in dataset.targets}
    run = DatasetRun(report=report)

    by_image: dict[tuple[int, int], list] = {}
    for i, e in enumerate(estimates):
        where = f"{source}:{e.line}" if getattr(e, "line", None) else f"{source} entry {i}"
        key = (e.scene_id, e.im_id)
        if key not in all_images:
            if unknown_images:
                run.skip(f"{where}: scene {e.scene_id} image {e.im_id} is not in {dataset.split_path}; row skipped")
        elif key not in image_set:
            continue  # done already, another rank's, or not a target
        elif e.obj_id not in objects:
            run.skip(f"{where}: obj_id {e.obj_id} is not in {dataset.models_dir}/models_info.json "
                     f"(has {dataset.obj_ids}); row skipped")
        else:
            by_image.setdefault(key, []).append((where, e))

    def process(key, run):
        return _refine_image(dataset, key[0], key[1], by_image[key], refiner, mode, run, heatmaps,
                             image_depth_units_problem, None if detections is None else detections.get(key, []))

    order = [k for k in dataset.image_keys if k in by_image]  # dataset order
    return run_images(order, process, items=lambda key: len(by_image[key]), unit="row", report=report,
                      desc="cir refine", progress=progress, sink=sink, critical=critical, run=run)


def _refine_image(dataset, scene_id, im_id, rows, refiner, mode, run, heatmaps, depth_units_problem,
                  detections=None):
    """The refined ``PoseEstimate`` of one image's rows (problem rows reported and left out)."""
    from ..data.results import PoseEstimate
    from .validate import pose_problem

    objects = refiner.objects
    skip, report = run.skip, run.report
    start = time.perf_counter()
    where_im = f"scene {scene_id} image {im_id}"
    image = dataset.image(scene_id, im_id)
    rgb, depth = image_arrays(image, mode)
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
    run.add_timings(res.timings)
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


