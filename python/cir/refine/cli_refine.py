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
from collections import OrderedDict

import numpy as np

from .presets import PRESET_NAMES


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, help="BOP dataset folder (camera.json, models/, split folders)")
    parser.add_argument("--split", default="test", help="split folder (default: test)")
    parser.add_argument("--init", required=True, help="initial poses, a BOP results CSV (any method's output)")
    parser.add_argument("--out", required=True, help="where to write the refined poses (BOP results CSV)")
    parser.add_argument("--mode", choices=("rgbd", "rgb"), default="rgbd", help="use the depth images (rgbd) or not (rgb)")
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--weights", help="checkpoint of a learned model (cir.model)")
    source.add_argument("--flow", choices=("dis",), default=None, help="training-free correspondences (default: dis)")
    parser.add_argument("--preset", choices=PRESET_NAMES, default="default", help="speed / accuracy trade-off")
    parser.add_argument("--targets-only", action="store_true", help="only images listed in test_targets_bop19.json")
    parser.add_argument("--models", default="models", help="models folder inside the dataset (default: models)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _report(msg: str) -> None:
    print(f"cir refine: {msg}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from ..data.bop import BopDataset
    from ..data.objects import Objects
    from ..data.results import PoseEstimate, read_results, write_results
    from .refiner import Refiner
    from .validate import check_depth, pose_problem

    try:
        ds = BopDataset(args.dataset, args.split, models=args.models)
        estimates = read_results(args.init)
        known_objs = set(ds.obj_ids)
    except (OSError, ValueError, KeyError) as err:
        _report(f"error: {err}")
        return 2
    all_images = set(ds.image_keys)
    image_set = set(all_images)
    if args.targets_only:
        if ds.targets is None:
            _report(f"error: --targets-only needs {os.path.join(ds.root, 'test_targets_bop19.json')}")
            return 2
        image_set &= {(int(t["scene_id"]), int(t["im_id"])) for t in ds.targets}

    bad = 0
    by_image: dict[tuple[int, int], list] = {}
    for e in estimates:
        where = f"{args.init}:{e.line}"
        key = (e.scene_id, e.im_id)
        if key not in all_images:
            _report(f"{where}: scene {e.scene_id} image {e.im_id} is not in {ds.split_path}; row skipped")
            bad += 1
        elif e.obj_id not in known_objs:
            _report(f"{where}: obj_id {e.obj_id} is not in {ds.models_dir}/models_info.json (has {sorted(known_objs)}); row skipped")
            bad += 1
        elif key in image_set:
            by_image.setdefault(key, []).append(e)
    order = [k for k in ds.image_keys if k in by_image]  # dataset order
    used = sorted({e.obj_id for k in order for e in by_image[k]})
    if not order:
        _report("nothing to refine")
        write_results(args.out, [])
        return 1
    objects = Objects(ds.load_objects(used))
    try:
        if args.weights:
            ref = Refiner.from_pretrained(args.weights, preset=args.preset, objects=objects, threads=args.threads)
        else:
            ref = Refiner(flow=args.flow or "dis", preset=args.preset, objects=objects, threads=args.threads)
    except (OSError, RuntimeError, ValueError) as err:
        _report(f"error: {err}")
        return 2

    out: list = []
    n_done = 0
    bar = tqdm(order, desc="cir refine", unit="img", disable=args.quiet, file=sys.stderr)
    for scene_id, im_id in bar:
        start = time.perf_counter()
        rows = by_image[(scene_id, im_id)]
        image = ds.image(scene_id, im_id)
        where_im = f"scene {scene_id} image {im_id}"
        try:
            rgb = image.rgb()
            depth = None
            if args.mode == "rgbd":
                if not image.has_depth:
                    raise ValueError("no depth image (use --mode rgb)")
                depth = check_depth(image.depth(), rgb.shape[:2])
        except (OSError, ValueError) as err:
            _report(f"{where_im}: {err}; its {len(rows)} row(s) skipped")
            bad += len(rows)
            continue
        K = np.asarray(image.K, dtype=np.float64)
        good = []
        for e in rows:
            problem = pose_problem(e.pose, K, rgb.shape[:2], np.asarray(objects[e.obj_id].points, np.float64))
            if problem:
                _report(f"{args.init}:{e.line}: {where_im}, obj_id {e.obj_id}: {problem}; row skipped")
                bad += 1
            else:
                good.append(e)
        if not good:
            continue
        try:
            res = ref.refine(rgb, depth, K, [e.obj_id for e in good], np.stack([e.pose for e in good]))
        except ValueError as err:
            _report(f"{where_im}: {err}; its {len(good)} row(s) skipped")
            bad += len(good)
            continue
        elapsed = time.perf_counter() - start
        init_time = good[0].time if all(e.time >= 0 for e in good) and len({e.time for e in good}) == 1 else 0.0
        for e, pose, score in zip(good, res.poses, res.scores):
            out.append(PoseEstimate(scene_id, im_id, e.obj_id, pose, float(score), float(init_time + elapsed)))
        n_done += len(good)
        bar.set_postfix(objects=len(good), s_per_img=f"{elapsed:.2f}")
    write_results(args.out, out)
    print(f"cir refine: refined {n_done} pose(s) in {len(order)} image(s), {bad} row(s) skipped; wrote {args.out}")
    return 0 if n_done else 1
