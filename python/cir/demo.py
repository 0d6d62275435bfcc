"""``cir demo``: synthesise a small scene, perturb the ground truth as the paper does, refine, score.

Writes under ``--out``: the synthetic dataset, ``init.csv`` and ``refined.csv``
(BOP results format), ``scores.json`` and one overlay PNG per image (red:
initial contours, green: refined). Prints the before/after table of ``cir eval``.

``cir demo --from-detections``: the same scene from masks alone, no initial pose. Noisy
detections are made from the ground truth (``detections.json``), ``cir.Estimator`` finds the
poses (``estimated.csv``) and each overlay draws the detections (yellow boxes and mask
outlines), the best hypothesis of each before refinement (red) and the final pose (green).
"""
from __future__ import annotations

import argparse
import json
import os
import time

from .refine.presets import PRESET_NAMES


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="cir_demo", help="output folder (default: ./cir_demo)")
    parser.add_argument("--mode", choices=("rgbd", "rgb"), default="rgbd")
    parser.add_argument("--preset", choices=PRESET_NAMES, default="default")
    parser.add_argument("--weights", default=None,
                        help="a learned model (checkpoint or shipped name; default: the shipped small-synth)")
    parser.add_argument("--flow", choices=("dis",), default=None, help="training-free DIS flow instead")
    parser.add_argument("--images", type=int, default=2, help="synthetic images (default 2)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--from-detections", action="store_true",
                        help="no initial poses: estimate them from noisy detections (cir.Estimator)")
    parser.add_argument("--threads", type=int, default=0,
                        help="torch CPU threads (default 0: torch's own setting, all cores; pass 1 on a machine "
                             "busy with other work, where OpenMP threads spin-waiting for a core slow BD-PnP down)")


def stage_line(timings: dict[str, float], objects: int) -> str:
    """The per-object stage times, labelled as thread time where they overlapped: objects that
    refined side by side in threads sum their stages, which can exceed the wall time ("total")."""
    n = max(objects, 1)
    stages = {k: v for k, v in timings.items() if k != "total"}
    text = ", ".join(f"{k} {v / n:.3f}" for k, v in stages.items())
    if sum(stages.values()) > 1.05 * timings.get("total", 0.0):
        return (f"thread-seconds per object by stage (objects refined side by side in threads, so these sum to "
                f"more than the {timings.get('total', 0.0) / n:.3f} s of wall time per object): {text}")
    return f"seconds per object by stage: {text}"


def score_table(before, after, time_before: float | None = None, time_after: float | None = None) -> str:
    """A text table of BOP19 recalls before and after refinement (``cir.eval.Scores``)."""
    rows = [("metric", "initial", "refined")]
    for m in before.tables:
        rows.append((f"AR_{m.upper()}", f"{before.average_recall_of(m):.3f}", f"{after.average_recall_of(m):.3f}"))
    rows.append(("AR (mean)", f"{before.average_recall:.3f}", f"{after.average_recall:.3f}"))
    if time_after is not None:
        rows.append(("s / object", "-" if time_before is None else f"{time_before:.3f}", f"{time_after:.3f}"))
    w = [max(len(r[i]) for r in rows) for i in range(3)]
    lines = [f"{r[0]:<{w[0]}}  {r[1]:>{w[1]}}  {r[2]:>{w[2]}}" for r in rows]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def _synthesise(args: argparse.Namespace, data: str):
    """The demo's scene: a small synthetic BOP dataset written to ``data``."""
    from .data.bop import BopDataset
    from .data.synth import generate

    print(f"cir demo: synthesising {args.images} image(s) into {data}")
    generate(data, scenes=1, images=args.images, seed=args.seed, num_procedural=6, objects_per_image=(3, 5), progress=False)
    return BopDataset(data)


def _refiner(args: argparse.Namespace, objects):
    """The refiner the options name, or None after printing why not."""
    from .refine.dataset import make_refiner

    try:
        if args.weights and args.flow:
            raise ValueError("give --weights or --flow, not both")
        return make_refiner(objects, weights=args.weights, flow=args.flow, preset=args.preset,
                            threads=args.threads or None)
    except (OSError, RuntimeError, ValueError) as err:
        print(f"cir demo: error: {err}")
        return None


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from .data.objects import Objects
    from .data.results import write_results
    from .eval import score_estimates
    from .render import Renderer
    from .refine.dataset import refine_estimates
    from .data.perturb import perturbed_ground_truth
    from .refine.viz import overlay, write_png

    if getattr(args, "from_detections", False):
        return run_from_detections(args)
    start = time.perf_counter()
    out = os.path.abspath(args.out)
    data = os.path.join(out, "dataset")
    ds = _synthesise(args, data)
    init = perturbed_ground_truth(ds, seed=args.seed)
    write_results(os.path.join(out, "init.csv"), init)
    print(f"cir demo: {len(init)} ground-truth poses perturbed (Euler std 15 deg, translation std 1, 1, 5 cm)")

    objects = Objects(ds.load_objects())
    refiner = _refiner(args, objects)
    if refiner is None:
        return 2
    what = "DIS flow" if args.flow == "dis" else f"learned model {args.weights or refiner.name}"
    print(f"cir demo: refining with {what}, {args.mode.upper()}, preset {args.preset!r}")
    result = refine_estimates(ds, init, refiner, mode=args.mode, progress=False)
    write_results(os.path.join(out, "refined.csv"), result.estimates)

    print("cir demo: scoring with cir eval (VSD, MSSD, MSPD)")
    before = score_estimates(ds, init)
    after = score_estimates(ds, result.estimates)
    per_obj = result.timings.get("total", 0.0) / max(result.objects, 1)
    print()
    print(score_table(before, after, None, per_obj))
    print("\n" + stage_line(result.timings, result.objects))
    with open(os.path.join(out, "scores.json"), "w") as f:
        json.dump({"initial": before.to_json(), "refined": after.to_json(), "mode": args.mode, "preset": args.preset,
                   "seconds_per_object": per_obj, "timings": result.timings}, f, indent=1)

    renderer = Renderer(dict(objects), 640, 480)
    init_by = {(e.scene_id, e.im_id, e.obj_id): e.pose for e in init}
    pngs = []
    for scene_id, im_id in sorted({(e.scene_id, e.im_id) for e in result.estimates}):
        es = [e for e in result.estimates if (e.scene_id, e.im_id) == (scene_id, im_id)]
        image = ds.image(scene_id, im_id)
        ids = [e.obj_id for e in es]
        img = overlay(image.rgb(), renderer, image.K, ids, np.stack([e.pose for e in es]),
                      initial=np.stack([init_by[(scene_id, im_id, o)] for o in ids]))
        path = os.path.join(out, f"overlay_{scene_id:06d}_{im_id:06d}.png")
        write_png(path, img)
        pngs.append(path)
    print(f"\ncir demo: overlays (red: initial, green: refined): {', '.join(pngs)}")
    print(f"cir demo: done in {time.perf_counter() - start:.1f} s; results in {out}")
    return 0


DETECTION_COLOUR = (255, 220, 0)


def run_from_detections(args: argparse.Namespace) -> int:
    """``cir demo --from-detections`` (see the module docstring)."""
    import cv2
    import numpy as np

    from .data.objects import Objects
    from .data.results import PoseEstimate, write_results
    from .estimate.dataset import estimate_dataset
    from .data.detections import filter_detections, write_detections
    from .estimate.estimator import Estimator
    from .data.noisy_detections import noisy_detections
    from .eval import score_estimates
    from .render import Renderer
    from .refine.viz import overlay, write_png

    start = time.perf_counter()
    out = os.path.abspath(args.out)
    data = os.path.join(out, "dataset")
    ds = _synthesise(args, data)
    dets = filter_detections(noisy_detections(ds, seed=args.seed), targets=ds.targets)
    write_detections(os.path.join(out, "detections.json"), dets)
    print(f"cir demo: {len(dets)} noisy detection(s) from the ground truth (jittered boxes, eroded/dilated masks)")
    objects = Objects(ds.load_objects())
    refiner = _refiner(args, objects)
    if refiner is None:
        return 2
    est = Estimator(objects=objects, refiner=refiner)
    what = "DIS flow" if args.flow == "dis" else f"learned model {args.weights or refiner.name}"
    print(f"cir demo: estimating from the detections, {len(est.grid)} rotation hypotheses, refining the best "
          f"{est.refine_top} with {what}, {args.mode.upper()}")
    run = estimate_dataset(ds, dets, est, mode=args.mode, progress=False, keep_outputs=True)
    write_results(os.path.join(out, "estimated.csv"), run.estimates)
    best = [PoseEstimate(s, i, o, p) for (s, i), o_ in run.outputs.items()
            for o, p in zip(o_.obj_ids, o_.initial_poses[:, 0])]
    print("cir demo: scoring with cir eval (VSD, MSSD, MSPD)")
    before = score_estimates(ds, best)
    after = score_estimates(ds, run.estimates)
    per_img = float(np.mean(run.image_seconds)) if run.image_seconds else 0.0
    print()
    print(score_table(before, after).replace("initial", "best hyp.").replace("refined", "final"))
    stages = ", ".join(f"{k} {v / max(run.images, 1):.2f}" for k, v in run.timings.items() if k != "total")
    print(f"\nseconds per image: {per_img:.2f} ({stages})")
    with open(os.path.join(out, "scores.json"), "w") as f:
        json.dump({"best_hypothesis": before.to_json(), "final": after.to_json(), "mode": args.mode,
                   "seconds_per_image": per_img, "timings": run.timings}, f, indent=1)

    renderer = Renderer(dict(objects), *ds.image_size)
    pngs = []
    for (scene_id, im_id), o in run.outputs.items():
        image = ds.image(scene_id, im_id)
        img = overlay(image.rgb(), renderer, image.K, o.obj_ids, o.poses, initial=o.initial_poses[:, 0])
        for d in (d for d in dets if (d.scene_id, d.im_id) == (scene_id, im_id)):
            x1, y1, x2, y2 = (int(round(v)) for v in d.box_xyxy)
            cv2.rectangle(img, (x1, y1), (x2, y2), DETECTION_COLOUR, 1)
            m = d.get_mask()
            if m is not None:
                contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
                cv2.drawContours(img, contours, -1, DETECTION_COLOUR, 1)
        path = os.path.join(out, f"overlay_{scene_id:06d}_{im_id:06d}.png")
        write_png(path, img)
        pngs.append(path)
    print(f"\ncir demo: overlays (yellow: detections, red: best hypothesis, green: final): {', '.join(pngs)}")
    print(f"cir demo: done in {time.perf_counter() - start:.1f} s; results in {out}")
    return 0
