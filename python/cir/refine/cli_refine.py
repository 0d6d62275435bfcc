"""``cir refine``: refine the poses of a BOP results CSV on a BOP dataset, writing the same format.

Images are processed one at a time, in dataset order; all estimates of an image
refine together as one batch. Rows that cannot be refined (an image or object
missing from the dataset, a pose behind the camera or outside the image, an
image whose depth is empty) are reported with their CSV line and left out of
the output; everything else is still processed. The ``time`` written for an
image is the initial estimate's time (when known) plus the refinement time.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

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
    parser.add_argument("--targets-only", action="store_true", help="only images listed in test_targets_bop19.json")
    parser.add_argument("--models", default="models", help="models folder inside the dataset (default: models)")
    parser.add_argument("--threads", type=int, default=0,
                        help="torch CPU threads (default 0: torch's own setting, all cores; pass 1 on a machine "
                             "busy with other work, where OpenMP threads spin-waiting for a core slow BD-PnP down)")
    parser.add_argument("--save-heatmaps", metavar="DIR", default=None,
                        help="with a learned model: write the last iteration's confidence maps per image as "
                             "DIR/SCENE_IMAGE.npz, for `cir viz --heatmaps DIR`")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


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


def refine_estimates(dataset: Any, estimates: list, refiner: Any, *, mode: str = "rgbd", targets_only: bool = False,
                     report: Callable[[str], None] = _stderr, progress: bool = True, source: str = "init",
                     heatmaps: str | None = None) -> DatasetRun:
    """Refine ``estimates`` (``PoseEstimate``, metres) on a ``BopDataset``, image by image.

    ``refiner.objects`` must hold every object named; rows that cannot be refined are passed to
    ``report`` and skipped. ``source`` names the estimates' file in the messages. ``heatmaps``: a
    folder for each image's last confidence maps (:func:`cir.refine.viz.save_heatmaps`); only a
    learned model gives them, for other estimators the images are reported without a file.
    """
    from tqdm import tqdm

    from ..data.results import PoseEstimate
    from .validate import check_depth, pose_problem

    objects = refiner.objects
    all_images = set(dataset.image_keys)
    image_set = set(all_images)
    if targets_only:
        if dataset.targets is None:
            raise FileNotFoundError(f"targets_only needs {os.path.join(dataset.root, 'test_targets_bop19.json')}")
        image_set &= {(int(t["scene_id"]), int(t["im_id"])) for t in dataset.targets}
    run = DatasetRun([])
    by_image: dict[tuple[int, int], list] = {}
    for i, e in enumerate(estimates):
        where = f"{source}:{e.line}" if getattr(e, "line", None) else f"{source} entry {i}"
        key = (e.scene_id, e.im_id)
        if key not in all_images:
            report(f"{where}: scene {e.scene_id} image {e.im_id} is not in {dataset.split_path}; row skipped")
            run.skipped += 1
        elif e.obj_id not in objects:
            report(f"{where}: obj_id {e.obj_id} is not in {dataset.models_dir}/models_info.json "
                   f"(has {dataset.obj_ids}); row skipped")
            run.skipped += 1
        elif key in image_set:
            by_image.setdefault(key, []).append((where, e))
    order = [k for k in dataset.image_keys if k in by_image]  # dataset order
    bar = tqdm(order, desc="cir refine", unit="img", disable=not progress, file=sys.stderr)
    for scene_id, im_id in bar:
        start = time.perf_counter()
        rows = by_image[(scene_id, im_id)]
        image = dataset.image(scene_id, im_id)
        where_im = f"scene {scene_id} image {im_id}"
        try:
            rgb = image.rgb()
            depth = None
            if mode == "rgbd":
                if not image.has_depth:
                    raise ValueError("no depth image (use --mode rgb)")
                depth = check_depth(image.depth(), rgb.shape[:2])
        except (OSError, ValueError) as err:
            report(f"{where_im}: {err}; its {len(rows)} row(s) skipped")
            run.skipped += len(rows)
            continue
        K = np.asarray(image.K, dtype=np.float64)
        good = []
        for where, e in rows:
            problem = pose_problem(e.pose, K, rgb.shape[:2], np.asarray(objects[e.obj_id].points, np.float64))
            if problem:
                report(f"{where}: {where_im}, obj_id {e.obj_id}: {problem}; row skipped")
                run.skipped += 1
            else:
                good.append(e)
        if not good:
            continue
        try:
            res = refiner.refine(rgb, depth, K, [e.obj_id for e in good], np.stack([e.pose for e in good]))
        except ValueError as err:
            report(f"{where_im}: {err}; its {len(good)} row(s) skipped")
            run.skipped += len(good)
            continue
        elapsed = time.perf_counter() - start
        times = {e.time for e in good}
        init_time = good[0].time if len(times) == 1 and good[0].time >= 0 else 0.0
        for e, pose, score in zip(good, res.poses, res.scores):
            run.estimates.append(PoseEstimate(scene_id, im_id, e.obj_id, pose, float(score), float(init_time + elapsed)))
        if heatmaps is not None:
            if res.confidence is None:
                report(f"{where_im}: the estimator gave no confidence maps; no heat map file written")
            else:
                from .viz import heatmap_path, save_heatmaps

                save_heatmaps(heatmap_path(heatmaps, scene_id, im_id), [e.obj_id for e in good], res.poses,
                              res.confidence)
        for k, v in res.timings.items():
            run.timings[k] = run.timings.get(k, 0.0) + v
        run.images += 1
        run.objects += len(good)
        bar.set_postfix(objects=len(good), s_per_img=f"{elapsed:.2f}")
    return run


def make_refiner(objects: Any, *, weights: str | None = None, flow: str | None = None, preset: str = "default",
                 threads: int | None = None):
    from .refiner import Refiner

    # neither: the shipped default model
    return Refiner(model=weights or flow, preset=preset, objects=objects, threads=threads)


def run(args: argparse.Namespace) -> int:
    from ..data.bop import BopDataset
    from ..data.objects import Objects
    from ..data.results import read_results, write_results

    if args.save_heatmaps and args.flow == "dis":
        _stderr("error: --save-heatmaps needs a learned model: DIS flow gives no confidence maps")
        return 2
    try:
        ds = BopDataset(args.dataset, args.split, models=args.models)
        estimates = read_results(args.init)
        known = set(ds.obj_ids)
        used = sorted({e.obj_id for e in estimates if e.obj_id in known})
        objects = Objects(ds.load_objects(used))
        refiner = make_refiner(objects, weights=args.weights, flow=args.flow, preset=args.preset, threads=args.threads or None)
        result = refine_estimates(ds, estimates, refiner, mode=args.mode, targets_only=args.targets_only,
                                  progress=not args.quiet, source=args.init, heatmaps=args.save_heatmaps)
    except (OSError, RuntimeError, ValueError, KeyError) as err:
        _stderr(f"error: {err}")
        return 2
    write_results(args.out, result.estimates)
    print(f"cir refine: refined {result.objects} pose(s) in {result.images} image(s), "
          f"{result.skipped} row(s) skipped; wrote {args.out}")
    return 0 if result.objects else 1
