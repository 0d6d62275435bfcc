"""Tracking through synthetic videos: AUC of ADD / ADD-S, re-acquisition, and object-frames per second.

    python benchmarks/bench_track.py [--scenes 2] [--frames 30] [--seed 21] [--methods small-synth,dis]
                                     [--threads 1,2] [--variants "tracker;naive"] [--mode rgbd|rgb]
                                     [--data DIR] [--name NAME]

The data are ``cir synth --video`` sequences (objects the shipped model never trained on; each has a
moving camera, an object carried through the scene and one that leaves the view and comes back),
with noisy detections from the ground truth for re-acquisition. Every track starts from the ground
truth of its scene's first frame. Per method, variant and thread count, side by side in one run:

* ``tracker``: ``cir.Tracker`` (its per-frame schedule, the lost checks, re-acquisition from the
  frame's detections), through :func:`cir.track.dataset.track_dataset`;
* ``naive``: what a user's loop would do, ``Refiner.refine`` on every frame from the last poses at
  the refiner's default schedule, every object reported every frame.

Scored with :func:`cir.eval.tracking.tracking_scores` (AUC x 100 in the table). Object-frames per
second = objects x frames / wall seconds of the loop (reading the frames included), after an
untimed warm-up of each refiner (two frames), so that no variant pays for the first use.
Writes benchmarks/out/NAME.json and .md.
"""
from __future__ import annotations

import argparse
import os
import platform
import shlex
import sys
import time

import numpy as np
import torch
from _dataset import open_test_set
from _report import markdown_table, write_report

import cir
from cir.data.detections import by_image, read_detections
from cir.data.noisy_detections import write_noisy_detections
from cir.data.results import PoseEstimate
from cir.eval.tracking import tracking_scores
from cir.refine.dataset import make_refiner
from cir.refine.presets import parse_overrides
from cir.track import Tracker
from cir.track.tracker import HOLD_UNSEEN, parse_hold_unseen
from cir.track.dataset import track_dataset


def naive(ds, refiner, objects, starts, mode: str = "rgbd") -> tuple[list, int]:
    """Refine every frame from the last poses, every object reported: (rows, object-frames)."""
    rows, count = [], 0
    for scene_id, init in starts.items():
        frames = sorted(im for s, im in ds.image_keys if s == scene_id)
        ids = [e.obj_id for e in init]
        poses = np.stack([e.pose for e in init])
        for im_id in frames:
            image = ds.image(scene_id, im_id)
            t0 = time.perf_counter()
            if im_id != frames[0]:
                out = refiner.refine(image.rgb(), image.depth() if mode == "rgbd" else None, image.K, ids, poses,
                                     objects=objects,
                                     check_depth=False)
                good = np.all(np.isfinite(out.poses), axis=(1, 2))
                poses = np.where(good[:, None, None], out.poses, poses)
            seconds = time.perf_counter() - t0
            rows += [PoseEstimate(scene_id, im_id, o, p, 1.0, seconds) for o, p in zip(ids, poses)]
            count += len(ids)
    return rows, count


def warm_up(ds, refiner, objects, starts, mode: str = "rgbd", second_refiner=None) -> None:
    """An untimed start and update on the first scene's first two frames: the renderers and caches
    the refiner builds on first use would otherwise count against the first variant only."""
    scene_id, init = next(iter(starts.items()))
    frames = sorted(im for s, im in ds.image_keys if s == scene_id)[:2]
    tracker = Tracker(objects=objects, refiner=refiner, second_refiner=second_refiner)
    for k, im_id in enumerate(frames):
        image = ds.image(scene_id, im_id)
        depth = image.depth() if mode == "rgbd" else None
        if k == 0:
            tracker.start(image.rgb(), depth, image.K, [e.obj_id for e in init], np.stack([e.pose for e in init]))
        else:
            tracker.update(image.rgb(), depth, image.K)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=None, help="sequences of a generated set (default 2)")
    ap.add_argument("--frames", type=int, default=None, help="frames per sequence of a generated set (default 30)")
    ap.add_argument("--seed", type=int, default=21)
    ap.add_argument("--objects", type=int, default=4, help="objects per sequence")
    ap.add_argument("--methods", default="small-synth,dis")
    ap.add_argument("--threads", default="1")
    ap.add_argument("--variants", default="tracker;naive",
                    help="';'-separated: naive, tracker, or NAME=FIELD=VALUE:FIELD=VALUE (a tracker whose "
                         "per-frame schedule changes, e.g. 'tracker7=num_views=7'; 'reacquire=track|full' sets the "
                         "Tracker's reacquire_schedule, 'hold_unseen=VALUE|none' its hold_unseen, "
                         "'reacquire_score=VALUE' its reacquire_score, 'second_refiner=none' no second "
                         "refiner beside a learned model)")
    ap.add_argument("--motion", default=None, choices=("constant_velocity",))
    ap.add_argument("--mode", default="rgbd", choices=("rgbd", "rgb"), help="rgb: the frames' depth is not used")
    ap.add_argument("--data", default=None, help="reuse/keep the video dataset here")
    ap.add_argument("--name", default="bench_track")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "out"))
    args = ap.parse_args()

    ds, dataset = open_test_set(args, images_flag="--frames", default_images=30, prefix="cir_bench_track", video=True,
                                objects_per_image=(args.objects, args.objects))
    root = dataset["root"]
    dets_path = os.path.join(root, "detections.json")
    if not os.path.isfile(dets_path):
        write_noisy_detections(root, dets_path, seed=0)
    size = ds.image_size
    detections = by_image(read_detections(dets_path, obj_ids=ds.obj_ids, image_size=(size[1], size[0])))
    objects = cir.Objects(ds.load_objects())
    starts = {s: [PoseEstimate(s, 0, i.obj_id, i.pose, 1.0, 0.0) for i in ds.image(s, 0).instances]
              for s in sorted({k[0] for k in ds.image_keys})}
    init = [e for rows in starts.values() for e in rows]
    rows = []
    for threads in [int(t) for t in args.threads.split(",")]:
        torch.set_num_threads(threads)
        for method in args.methods.split(","):
            refiner = make_refiner(objects, flow="dis" if method == "dis" else None,
                                   weights=None if method == "dis" else method)
            # the trackers' default second refiner beside a learned model, made once for every variant
            second = None if method == "dis" else make_refiner(objects, flow="dis")
            warm_up(ds, refiner, objects, starts, args.mode, second)
            for variant in args.variants.split(";"):
                name, _, fields = variant.partition("=")
                load0 = os.getloadavg()[0]
                start = time.perf_counter()
                if name != "naive":  # a tracker, with its schedule changes
                    tracker_fields = ("reacquire=", "hold_unseen=", "reacquire_score=", "second_refiner=")
                    items = [f for f in fields.split(":") if f and not f.startswith(tracker_fields)]
                    given = dict(f.split("=", 1) for f in fields.split(":") if f.startswith(tracker_fields))
                    options = {"reacquire_schedule": given.get("reacquire", "auto"),
                               "hold_unseen": parse_hold_unseen(given["hold_unseen"]) if "hold_unseen" in given
                               else HOLD_UNSEEN,
                               "reacquire_score": float(given["reacquire_score"]) if "reacquire_score" in given
                               else None,
                               "second_refiner": None if given.get("second_refiner") == "none" else second}
                    schedule = parse_overrides(items, "--variants")  # changes to the per-frame defaults

                    def make(schedule=schedule, options=options):
                        return Tracker(objects=objects, refiner=refiner, schedule=schedule, motion=args.motion,
                                       **options)

                    run = track_dataset(ds, make, init=init, detections=detections, mode=args.mode, progress=False,
                                        report=lambda m: None)
                    ests, object_frames = run.estimates, sum(len(r) * len(ds.scene(s).im_ids)
                                                            for s, r in starts.items())
                    stages = {f"s_{k}": run.timings.get(k, 0.0) for k in ("refine", "judge", "reacquire")}
                else:
                    ests, object_frames = naive(ds, refiner, objects, starts, args.mode)
                    stages = {}
                wall = time.perf_counter() - start
                scores = tracking_scores(ds, ests).to_json()
                row = {"method": method, "variant": variant, "mode": args.mode, "threads": threads, "motion": args.motion,
                       "auc_add": scores["auc_add"], "auc_adds": scores["auc_adds"], "auc_add_s": scores["auc_add_s"],
                       "symmetric": scores["symmetric"], "per_object": scores["per_object"],
                       "object_frames": object_frames, "rows": len(ests), "seconds": wall,
                       "object_frames_per_s": object_frames / wall, "returns": scores["returns"],
                       "recovered": scores["recovered"], "frames_to_recover_max": scores["frames_to_recover_max"],
                       "loadavg_start": load0, "loadavg_end": os.getloadavg()[0], **stages}
                rows.append(row)
                print(f"{method:12s} {variant:8s} {threads} thr  ADD {100 * row['auc_add']:6.2f}  ADD-S "
                      f"{100 * row['auc_adds']:6.2f}  ADD(-S) {100 * row['auc_add_s']:6.2f}  "
                      f"{row['object_frames_per_s']:6.2f} obj-frames/s  "
                      f"recovered {row['recovered']}/{row['returns']} (max {row['frames_to_recover_max']} frames)"
                      + "".join(f"  {k[2:]} {v:.1f} s" for k, v in stages.items()), flush=True)
    table = markdown_table(["method", "variant", "threads", "AUC ADD", "AUC ADD-S", "AUC ADD(-S)", "object-frames/s",
                            "recovered (max frames)"],
                           [[r["method"], r["variant"], r["threads"], f"**{100 * r['auc_add']:.1f}**",
                             f"**{100 * r['auc_adds']:.1f}**", f"**{100 * r['auc_add_s']:.1f}**",
                             f"{r['object_frames_per_s']:.2f}",
                             f"{r['recovered']}/{r['returns']} ({r['frames_to_recover_max']})"] for r in rows])
    print(table)
    command = "python benchmarks/bench_track.py " + shlex.join(sys.argv[1:])
    result = {"command": command.strip(), "dataset": {"root": root, "scenes": dataset["scenes"], "frames": dataset["images_per_scene"],
                                                      "seed": args.seed, "objects": args.objects},
              "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch": torch.__version__,
                          "cir": cir.__version__}, "rows": rows}
    write_report(args.out, args.name, result, "Tracking through synthetic videos", table)


if __name__ == "__main__":
    main()
