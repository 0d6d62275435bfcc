"""Tracking over a BOP dataset: the library behind ``cir track``.

A scene is a sequence and its images, in image-id order, are its frames. The tracks of a scene
start from the initial estimates of its first frame (a BOP results CSV), or, without them, from
the estimator on the first frame's detections. Each frame gives one row per tracked object (a
lost object has none); a row's ``time`` is its frame's seconds. A frame that cannot be read is
reported and skipped, and the tracks go on with the next. The shared dataset runner
(:mod:`cir.dataset_run`) takes whole scenes as its unit: a scene's rows are written when the
scene is done, so ``--resume`` and ``torchrun`` shards work scene by scene.
"""
from __future__ import annotations

import contextlib
import sys
import time
from typing import Any, Callable, ContextManager

import numpy as np

from ..dataset_run import DatasetRun, run_images


def _stderr(msg: str) -> None:
    print(f"cir track: {msg}", file=sys.stderr)


def track_dataset(dataset: Any, make_tracker: Callable[[], Any], *, init: list | None = None,
                  detections: dict | None = None, mode: str = "rgbd", report: Callable[[str], None] = _stderr,
                  progress: bool = True, done: set | None = None, sink: Callable[[list], None] | None = None,
                  critical: Callable[[], ContextManager] = contextlib.nullcontext) -> DatasetRun:
    """Track every scene that has a start (``init`` rows or ``detections`` on its first frame).

    ``make_tracker()`` gives a fresh ``cir.Tracker`` per scene. ``init``: ``PoseEstimate`` rows (only
    those of each scene's first frame are used); ``detections``: ``{(scene_id, im_id): [Detection]}``,
    for the start without ``init`` and for re-acquiring lost objects. ``done``: image keys of scenes
    to leave out (finished, or another rank's).
    """
    from ..data.results import PoseEstimate
    from ..refine.dataset import image_arrays

    frames: dict[int, list[int]] = {}
    for scene_id, im_id in dataset.image_keys:
        frames.setdefault(scene_id, []).append(im_id)
    for f in frames.values():
        f.sort()
    starts: dict[int, list] = {}
    for e in init or ():
        if e.scene_id in frames and e.im_id == frames[e.scene_id][0]:
            starts.setdefault(e.scene_id, []).append(e)
    run = DatasetRun(report=report)
    run.summary.unit = "scene"
    skip_scenes = {k[0] for k in done or ()}
    scenes = []
    for s in frames:
        if s in skip_scenes:
            continue
        if s in starts or (init is None and detections and detections.get((s, frames[s][0]))):
            scenes.append(s)
        else:
            what = "no row of the initial poses" if init is not None else "no detection"
            run.skip(f"scene {s}: {what} in its first frame (image {frames[s][0]}); not tracked", 0)

    def load(scene_id: int, im_id: int):
        image = dataset.image(scene_id, im_id)
        rgb, depth = image_arrays(image, mode)
        return rgb, depth, np.asarray(image.K, np.float64)

    first = [make_tracker()] if scenes else []  # made here so a bad tracker setting fails the run, not each scene

    def process(key, run):
        scene_id = key[0]
        tracker = first.pop() if first else make_tracker()
        rows: list = []
        started = False
        for im_id in frames[scene_id]:
            t0 = time.perf_counter()
            dets = None if detections is None else detections.get((scene_id, im_id), [])
            try:
                rgb, depth, K = load(scene_id, im_id)
                if not started:
                    if scene_id in starts:
                        state = tracker.start(rgb, depth, K, [e.obj_id for e in starts[scene_id]],
                                              np.stack([e.pose for e in starts[scene_id]]))
                    else:
                        state = tracker.start_from_detections(rgb, depth, K, dets)
                    started = True
                else:
                    state = tracker.update(rgb, depth, K, detections=dets)
            except Exception as err:  # one bad frame: reported, the tracks go on with the next
                from ..io import describe_error

                run.skip(f"scene {scene_id} image {im_id}: {describe_error(err)}; frame skipped")
                continue
            seconds = time.perf_counter() - t0
            rows += [PoseEstimate(scene_id, im_id, state.obj_ids[i], state.poses[i], float(state.scores[i]), seconds)
                     for i in state.tracked]
            run.add_timings(state.timings)
        return rows

    keys = [(s, frames[s][0]) for s in scenes]
    return run_images(keys, process, items=lambda key: len(frames[key[0]]), unit="frame", report=report,
                      desc="cir track", progress=progress, sink=sink, critical=critical, run=run)
