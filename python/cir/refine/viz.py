"""Overlay pictures: model contours at the initial (red) and refined (green) poses over the image.

``cir viz --dataset D --results R.csv [--init INIT.csv] --out DIR`` writes one PNG per image.
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import Any, Sequence

import cv2
import numpy as np

INIT_COLOUR = (255, 40, 40)  # RGB
REFINED_COLOUR = (60, 255, 60)
GT_COLOUR = (80, 160, 255)


def draw_contours(rgb: np.ndarray, renderer: Any, K: np.ndarray, obj_ids: Sequence[int], poses: np.ndarray,
                  colour: tuple[int, int, int], thickness: int = 2) -> np.ndarray:
    """Draw the silhouette outline of each object at its pose (N, 4, 4) onto a copy of rgb (H, W, 3) uint8."""
    out = np.ascontiguousarray(rgb.copy())
    H, W = out.shape[:2]
    for obj_id, pose in zip(obj_ids, poses):
        if not (np.all(np.isfinite(pose)) and pose[2, 3] > 0):
            continue
        mask = renderer.render(obj_id, pose, K, rgb=False, width=W, height=H).mask[0]
        contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        # a dark rim under the colour keeps the line visible on any background
        cv2.drawContours(out, contours, -1, (0, 0, 0), thickness + 2, lineType=cv2.LINE_AA)
        cv2.drawContours(out, contours, -1, colour, thickness, lineType=cv2.LINE_AA)
    return out


def overlay(rgb: np.ndarray, renderer: Any, K: np.ndarray, obj_ids: Sequence[int], refined: np.ndarray,
            initial: np.ndarray | None = None, ground_truth: np.ndarray | None = None) -> np.ndarray:
    """The image with contours: ground truth (blue, optional), initial (red, optional), refined (green)."""
    img = np.asarray(rgb)
    if img.dtype != np.uint8:
        img = (np.clip(img, 0, 1) * 255).round().astype(np.uint8)
    if ground_truth is not None:
        img = draw_contours(img, renderer, K, obj_ids, ground_truth, GT_COLOUR, 1)
    if initial is not None:
        img = draw_contours(img, renderer, K, obj_ids, initial, INIT_COLOUR, 2)
    return draw_contours(img, renderer, K, obj_ids, refined, REFINED_COLOUR, 2)


def write_png(path: str, rgb: np.ndarray) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if not cv2.imwrite(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, help="BOP dataset folder")
    parser.add_argument("--split", default="test")
    parser.add_argument("--results", required=True, help="refined poses (BOP results CSV)")
    parser.add_argument("--init", default=None, help="initial poses (BOP results CSV), drawn in red")
    parser.add_argument("--out", required=True, help="folder for the PNGs")
    parser.add_argument("--gt", action="store_true", help="also draw the ground truth (thin blue)")
    parser.add_argument("--max-images", type=int, default=None, help="stop after this many images")


def run(args: argparse.Namespace) -> int:
    from ..data.bop import BopDataset
    from ..data.results import read_results
    from ..render import Renderer

    try:
        ds = BopDataset(args.dataset, args.split)
        refined = read_results(args.results)
        initial = read_results(args.init) if args.init else []
    except (OSError, ValueError) as err:
        print(f"cir viz: error: {err}", file=sys.stderr)
        return 2
    keys = set(ds.image_keys)
    by_image: dict[tuple[int, int], list] = {}
    for e in refined:
        if (e.scene_id, e.im_id) in keys and e.obj_id in ds.models_info:
            by_image.setdefault((e.scene_id, e.im_id), []).append(e)
        else:
            print(f"cir viz: {args.results}:{e.line}: scene {e.scene_id} image {e.im_id} obj {e.obj_id} "
                  "is not in the dataset; skipped", file=sys.stderr)
    init_by_key: dict[tuple[int, int, int], list] = {}
    for e in initial:
        init_by_key.setdefault((e.scene_id, e.im_id, e.obj_id), []).append(e)
    used = sorted({e.obj_id for es in by_image.values() for e in es} | {e.obj_id for e in initial if e.obj_id in ds.models_info})
    renderer = Renderer(ds.load_objects(used, n_points=10), 640, 480)
    written = 0
    for scene_id, im_id in [k for k in ds.image_keys if k in by_image]:
        if args.max_images is not None and written >= args.max_images:
            break
        image = ds.image(scene_id, im_id)
        es = by_image[(scene_id, im_id)]
        ids = [e.obj_id for e in es]
        init = [e.pose for e in initial if (e.scene_id, e.im_id) == (scene_id, im_id) and e.obj_id in ds.models_info]
        init_ids = [e.obj_id for e in initial if (e.scene_id, e.im_id) == (scene_id, im_id) and e.obj_id in ds.models_info]
        img = image.rgb()
        if args.gt:
            img = draw_contours(img, renderer, image.K, [i.obj_id for i in image.instances],
                                np.stack([i.pose for i in image.instances]), GT_COLOUR, 1)
        if init:
            img = draw_contours(img, renderer, image.K, init_ids, np.stack(init), INIT_COLOUR, 2)
        img = draw_contours(img, renderer, image.K, ids, np.stack([e.pose for e in es]), REFINED_COLOUR, 2)
        path = os.path.join(args.out, f"{scene_id:06d}_{im_id:06d}.png")
        write_png(path, img)
        written += 1
    print(f"cir viz: wrote {written} PNG(s) to {args.out} (red: initial, green: refined{', blue: ground truth' if args.gt else ''})")
    return 0
