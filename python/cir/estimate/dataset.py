"""Pose estimation over a BOP dataset: the library behind ``cir estimate`` (and ``cir demo``).

:func:`estimate_dataset` runs an :class:`~cir.estimate.estimator.Estimator` on the detections of
each image through the shared dataset runner (:mod:`cir.dataset_run`). It reads nothing of the
ground truth: images, ``scene_camera.json`` and the models. A broken image (unreadable, no depth
in RGB-D mode) is reported and skipped; the rest go on. The ``time`` of a row is the wall time of
its image (reading, hypotheses, scoring, refinement, final scoring) plus the detector's time for
that image when the detections give it, the same for every row of the image.
"""
from __future__ import annotations

import contextlib
import sys
import time
from typing import Any, Callable, ContextManager

from ..dataset_run import DatasetRun, run_images


def _stderr(msg: str) -> None:
    print(f"cir estimate: {msg}", file=sys.stderr)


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
                     unknown_images: bool = True) -> DatasetRun:
    """Estimate poses for ``detections`` (already filtered) on a BopDataset, image by image.

    ``done``: (scene_id, im_id) to leave out (a resumed run's finished images). ``sink`` gets each
    image's estimates as soon as they are ready, inside a ``critical()`` block (see ``cir.io``).
    ``keep_outputs``: keep each image's ``EstimateOutput`` in ``run.outputs``.
    ``unknown_images=False``: detections of images the dataset lacks go unreported (ranks other than 0).
    """
    from ..data.detections import by_image
    from ..data.results import PoseEstimate
    from ..refine.dataset import image_arrays

    run = DatasetRun(report=report)
    all_images = set(dataset.image_keys)
    groups = by_image(detections)
    for key in sorted(set(groups) - all_images) if unknown_images else ():
        run.skip(f"{groups[key][0].where}: scene {key[0]} image {key[1]} is not in {dataset.split_path}; "
                 f"its {len(groups[key])} detection(s) skipped", len(groups[key]))

    def process(key, run):
        start = time.perf_counter()
        dets = groups[key]
        image = _image(dataset, *key)
        rgb, depth = image_arrays(image, mode)
        out = estimator.estimate(rgb, depth, image.K, dets)
        det_times = [d.time for d in dets if d.time is not None and d.time >= 0]
        total = time.perf_counter() - start + (max(det_times) if det_times else 0.0)
        run.add_timings(out.timings)
        if keep_outputs:
            run.outputs[key] = out
        return [PoseEstimate(key[0], key[1], det.obj_id, pose, float(score), float(total))
                for det, pose, score in zip(dets, out.poses, out.scores)]

    order = [k for k in dataset.image_keys if k in groups and k not in (done or ())]
    return run_images(order, process, items=lambda key: len(groups[key]), unit="detection", report=report,
                      desc="cir estimate", progress=progress, sink=sink, critical=critical, run=run)
