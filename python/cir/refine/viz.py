"""Overlay pictures: model contours at the initial (red) and refined (green) poses over the image.

``cir viz --dataset D --results R.csv [--init INIT.csv] --out DIR`` writes one PNG per image.
With ``--heatmaps H`` (written by ``cir refine --weights W --save-heatmaps H``) each PNG gets a
second panel: the learned model's confidence of the last inner iteration (image -> render weights,
mean over the views) pasted over a dimmed copy of the image at each object's last crop, with a
colour bar. A results CSV cannot carry those maps, hence the side files.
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
    """Write an RGB image as PNG, atomically (a complete file or the old one)."""
    from ..io import atomic_path

    with atomic_path(path) as tmp:
        if not cv2.imwrite(tmp, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {path}")


HEATMAP_KEYS = ("obj_ids", "poses", "i2r", "r2i", "boxes", "crop_size", "stride", "offset")
COLOUR_BAR_WIDTH = 56  # pixels right of the heat map panel: the bar and its labels


def write_gif(path: str, frames: Sequence[np.ndarray], fps: float = 10.0) -> None:
    """An animated GIF of (H, W, 3) uint8 frames, looping, written atomically."""
    from PIL import Image

    from ..io import atomic_path

    images = [Image.fromarray(np.ascontiguousarray(f)) for f in frames]
    if not images:
        raise ValueError("write_gif: no frames")
    with atomic_path(path) as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                       duration=max(1, int(round(1000 / fps))), loop=0)


def heatmap_path(folder: str, scene_id: int, im_id: int) -> str:
    return os.path.join(folder, f"{scene_id:06d}_{im_id:06d}.npz")


def save_heatmaps(path: str, obj_ids: Sequence[int], poses: np.ndarray, confidence: Any) -> None:
    """Write one image's ``RefineOutput.confidence`` (a ``ConfidenceMaps``) with its refined poses."""
    from ..io import atomic_path

    with atomic_path(path) as tmp:  # tmp ends in .npz, so numpy adds nothing to the name
        _savez(tmp, obj_ids, poses, confidence)


def _savez(path: str, obj_ids: Sequence[int], poses: np.ndarray, confidence: Any) -> None:
    np.savez_compressed(path, obj_ids=np.asarray(obj_ids, np.int64), poses=np.asarray(poses, np.float64),
                        i2r=confidence.i2r.astype(np.float32), r2i=confidence.r2i.astype(np.float32),
                        boxes=np.asarray(confidence.boxes, np.float64), crop_size=np.asarray(confidence.crop_size),
                        stride=np.int64(confidence.stride), offset=np.int64(confidence.offset))


def load_heatmaps(path: str) -> dict[str, np.ndarray]:
    """Read a file of :func:`save_heatmaps`; ``ValueError`` naming the file when it is not one."""
    try:
        with np.load(path) as f:
            data = {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError) as err:
        raise ValueError(f"{path}: not a heat map file of `cir refine --save-heatmaps` ({err})") from None
    missing = [k for k in HEATMAP_KEYS if k not in data]
    if missing:
        raise ValueError(f"{path}: not a heat map file of `cir refine --save-heatmaps` (missing {missing})")
    M = len(data["obj_ids"])
    if data["i2r"].ndim != 4 or len(data["i2r"]) != M or data["boxes"].shape != (M, 4):
        raise ValueError(f"{path}: inconsistent shapes: obj_ids {M}, i2r {data['i2r'].shape}, boxes {data['boxes'].shape}")
    return data


def paste_on_image(maps: np.ndarray, boxes: np.ndarray, crop_size: Sequence[int], image_size: tuple[int, int],
                   stride: int = 4, offset: int = 1) -> np.ndarray:
    """(H, W) float32: per-object grid maps (M, H4, W4) resampled into the image through their crop boxes.

    NaN where no crop covers the pixel; where crops overlap, the larger value. The map is exact
    (grid cell j is crop pixel offset + stride j; crop pixel c covers x1 + [c, c + 1] (x2 - x1) / width).
    """
    H, W = image_size
    cw, ch = int(crop_size[0]), int(crop_size[1])
    out = np.full((H, W), np.nan, np.float32)
    for grid, (x1, y1, x2, y2) in zip(maps, boxes):
        ax, ay = cw / (x2 - x1), ch / (y2 - y1)
        # image pixel -> grid coordinates (for WARP_INVERSE_MAP)
        A = np.array([[ax / stride, 0, (-ax * x1 - 0.5 - offset) / stride],
                      [0, ay / stride, (-ay * y1 - 0.5 - offset) / stride]])
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        g = np.ascontiguousarray(grid, np.float32)
        val = cv2.warpAffine(g, A, (W, H), flags=flags, borderMode=cv2.BORDER_REPLICATE)
        cover = cv2.warpAffine(np.ones_like(g), A, (W, H), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        inside = cover > 0.5
        out[inside] = np.fmax(out[inside], val[inside])
    return out


def heatmap_panel(rgb: np.ndarray, heat: np.ndarray, title: str = "confidence") -> np.ndarray:
    """The image dimmed to grey, ``heat`` (H, W) in [0, 1] (NaN = none) colour-mapped over it, and a colour bar."""
    H, W = rgb.shape[:2]
    grey = cv2.cvtColor(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
    panel = (grey.astype(np.float32) * 0.5).astype(np.uint8)
    has = np.isfinite(heat)
    if has.any():
        colours = _colourmap(np.where(has, heat, 0))
        mix = 0.7 * colours.astype(np.float32) + 0.3 * panel.astype(np.float32)
        panel[has] = mix[has].round().astype(np.uint8)
    else:
        cv2.putText(panel, "no heat map", (8, H // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(panel, title, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    # colour bar: 1 at the top, 0 at the bottom
    bar = np.full((H, COLOUR_BAR_WIDTH, 3), 255, np.uint8)
    top, bottom = 12, H - 12
    ramp = np.linspace(1, 0, bottom - top)[:, None].repeat(14, axis=1)
    bar[top:bottom, 4:18] = _colourmap(ramp)
    for value, y in ((1.0, top), (0.5, (top + bottom) // 2), (0.0, bottom - 1)):
        cv2.putText(bar, f"{value:.1f}", (22, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([panel, bar], axis=1)


def _colourmap(values: np.ndarray) -> np.ndarray:
    u8 = (np.clip(values, 0, 1) * 255).round().astype(np.uint8)
    return cv2.applyColorMap(u8, cv2.COLORMAP_JET)[..., ::-1]  # BGR -> RGB


def image_heatmap(data: dict[str, np.ndarray], image_size: tuple[int, int]) -> np.ndarray:
    """(H, W) mean over the views of the image -> render confidence, pasted at the objects' last crops."""
    return paste_on_image(data["i2r"].mean(axis=1), data["boxes"], data["crop_size"], image_size,
                          int(data["stride"]), int(data["offset"]))


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, help="BOP dataset folder")
    parser.add_argument("--split", default="test")
    parser.add_argument("--results", required=True, help="refined poses (BOP results CSV)")
    parser.add_argument("--init", default=None, help="initial poses (BOP results CSV), drawn in red")
    parser.add_argument("--out", required=True, help="folder for the PNGs")
    parser.add_argument("--gt", action="store_true", help="also draw the ground truth (thin blue)")
    parser.add_argument("--max-images", type=int, default=None, help="stop after this many images")
    parser.add_argument("--gif", action="store_true",
                        help="also one animated GIF per scene (a tracked sequence: every frame in image-id order, "
                             "those without a row too), OUT/scene_SSSSSS.gif")
    parser.add_argument("--fps", type=float, default=10.0, help="frames per second of --gif (default 10)")
    parser.add_argument("--heatmaps", metavar="DIR", default=None,
                        help="confidence maps written by `cir refine --weights W --save-heatmaps DIR`: "
                             "adds a heat map panel (last iteration, image->render, mean over views)")


def run(args: argparse.Namespace) -> int:
    from ..data.bop import BopDataset
    from ..data.results import read_results
    from ..io import EXIT_FAILED, EXIT_INTERRUPTED, OutputPathError, RunSummary, check_output_dir, describe_error
    from ..render import Renderer

    try:
        check_output_dir(args.out, "--out")
        ds = BopDataset(args.dataset, args.split)
        refined = read_results(args.results)
        initial = read_results(args.init) if args.init else []
    except (OSError, ValueError, KeyError) as err:
        print(f"cir viz: error: {describe_error(err)}", file=sys.stderr)
        return EXIT_FAILED
    if args.heatmaps is not None and not os.path.isdir(args.heatmaps):
        print(f"cir viz: error: --heatmaps {args.heatmaps}: no such folder (write it with "
              "`cir refine --weights W --save-heatmaps DIR`)", file=sys.stderr)
        return EXIT_FAILED
    summary = RunSummary()
    keys = set(ds.image_keys)
    by_image: dict[tuple[int, int], list] = {}
    for e in refined:
        if (e.scene_id, e.im_id) in keys and e.obj_id in ds.models_info:
            by_image.setdefault((e.scene_id, e.im_id), []).append(e)
        else:
            message = (f"{args.results}:{e.line}: scene {e.scene_id} image {e.im_id} obj {e.obj_id} "
                       "is not in the dataset; skipped")
            print(f"cir viz: {message}", file=sys.stderr)
            summary.skip(message)
    order = [k for k in ds.image_keys if k in by_image][:args.max_images]
    if getattr(args, "gif", False):  # every frame of the scenes drawn, in image-id order
        if not args.fps > 0:
            print(f"cir viz: error: --fps must be > 0, got {args.fps}", file=sys.stderr)
            return EXIT_FAILED
        scenes = {k[0] for k in order}
        order = sorted(k for k in ds.image_keys if k[0] in scenes)
    frames: dict[int, list[np.ndarray]] = {}
    try:
        renderer = Renderer(ds.load_objects(_needed_objects(ds, order, by_image, initial, args.gt), n_points=10),
                            640, 480)
    except (OSError, ValueError, KeyError) as err:
        print(f"cir viz: error: {describe_error(err)}", file=sys.stderr)
        return EXIT_FAILED
    try:
        for scene_id, im_id in order:
            try:  # one bad image (a corrupt RGB, a bad pose) never costs the others
                img = _overlay_image(ds.image(scene_id, im_id), renderer, by_image.get((scene_id, im_id), []),
                                     initial, ds.models_info, args)
                write_png(os.path.join(args.out, f"{scene_id:06d}_{im_id:06d}.png"), img)
                if getattr(args, "gif", False):
                    frames.setdefault(scene_id, []).append(img[::2, ::2])
            except Exception as err:
                message = f"scene {scene_id} image {im_id}: {describe_error(err)}; no PNG written"
                print(f"cir viz: {message}", file=sys.stderr)
                summary.skip(message)
                continue
            summary.done += 1
    except KeyboardInterrupt:
        print(f"cir viz: interrupted after {summary.done} PNG(s) in {args.out}", file=sys.stderr)
        return EXIT_INTERRUPTED
    for scene_id, images in frames.items():
        path = os.path.join(args.out, f"scene_{scene_id:06d}.gif")
        try:
            write_gif(path, images, args.fps)
            print(f"cir viz: wrote {path} ({len(images)} frames)")
        except OSError as err:
            message = f"scene {scene_id}: could not write {path} ({err.strerror or err})"
            print(f"cir viz: {message}", file=sys.stderr)
            summary.skip(message)
    heat = ", right: last-iteration confidence" if args.heatmaps is not None else ""
    summary.print("cir viz")
    print(f"cir viz: wrote {summary.done} PNG(s) to {args.out} (red: initial, green: refined"
          f"{', blue: ground truth' if args.gt else ''}{heat})")
    return summary.exit_code()


def _needed_objects(ds: Any, order: list, by_image: dict, initial: list, gt: bool) -> list[int]:
    """Every object drawn: the results', the initial poses' and, with --gt, the ground truth's."""
    used = {e.obj_id for es in by_image.values() for e in es}
    used |= {e.obj_id for e in initial if e.obj_id in ds.models_info}
    if gt:
        for scene_id, im_id in order:
            try:
                used |= {i.obj_id for i in ds.image(scene_id, im_id).instances if i.obj_id in ds.models_info}
            except (OSError, ValueError, KeyError):
                pass  # reported when the image is drawn
    return sorted(used)


def _overlay_image(image: Any, renderer: Any, es: list, initial: list, models_info: dict,
                   args: argparse.Namespace) -> np.ndarray:
    key = (image.scene_id, image.im_id)
    init = [e for e in initial if (e.scene_id, e.im_id) == key and e.obj_id in models_info]
    img = image.rgb()
    if args.gt:
        gt = [i for i in image.instances if i.obj_id in models_info]
        if gt:
            img = draw_contours(img, renderer, image.K, [i.obj_id for i in gt], np.stack([i.pose for i in gt]),
                                GT_COLOUR, 1)
    if init:
        img = draw_contours(img, renderer, image.K, [e.obj_id for e in init], np.stack([e.pose for e in init]),
                            INIT_COLOUR, 2)
    if es:  # a tracked sequence's frame may have no row (every object lost)
        img = draw_contours(img, renderer, image.K, [e.obj_id for e in es], np.stack([e.pose for e in es]),
                            REFINED_COLOUR, 2)
    if args.heatmaps is not None:
        img = np.concatenate([img, _heat_panel(args.heatmaps, image, es)], axis=1)
    return img


def _heat_panel(folder: str, image: Any, estimates: list) -> np.ndarray:
    rgb = image.rgb()
    path = heatmap_path(folder, image.scene_id, image.im_id)
    where = f"cir viz: scene {image.scene_id} image {image.im_id}"
    if not os.path.exists(path):
        print(f"{where}: no heat map file {path}; panel left empty", file=sys.stderr)
        return heatmap_panel(rgb, np.full(rgb.shape[:2], np.nan, np.float32))
    try:
        data = load_heatmaps(path)
    except ValueError as err:
        print(f"{where}: {err}; panel left empty", file=sys.stderr)
        return heatmap_panel(rgb, np.full(rgb.shape[:2], np.nan, np.float32))
    # the maps belong to the run that wrote these results: the same objects at the same poses (to 1 mm)
    mine = sorted(zip(data["obj_ids"].tolist(), data["poses"][:, :3, 3].tolist()))
    theirs = sorted((e.obj_id, e.pose[:3, 3].tolist()) for e in estimates)
    same = [a[0] for a in mine] == [b[0] for b in theirs] and np.allclose(
        [a[1] for a in mine], [b[1] for b in theirs], atol=1e-3)
    if not same:
        print(f"{where}: {path} holds other objects or poses than the results (another run?); drawn anyway",
              file=sys.stderr)
    return heatmap_panel(rgb, image_heatmap(data, rgb.shape[:2]), "confidence, last iteration")
