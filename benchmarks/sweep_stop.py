"""Adaptive outer loops, swept from one run: recall and outer loops per object for each threshold.

One refinement with the full schedule records every object's pose at the start of each inner
iteration (the pose the estimator's ``revise`` is given) and its final pose. Stopping after outer
loop k, once that loop moved no model point by more than X mm, leaves the poses of loops 1..k
as they were and skips the rest, so the recall of every threshold follows exactly from the one
run, without refining again. Two criteria are swept:

- ``outer``: the motion over the whole outer loop (``RefineConfig(skip_mm=X,
  skip_window=inner_loops)``);
- ``lastM``: the motion over the loop's last M inner iterations (``skip_mm=X, skip_window=M``;
  the update jitters by a few mm from step to step, so the last few steps' net motion says
  more than one step's).

The time column is the share of outer loops run (each outer loop costs about the same: one
``begin`` and the same number of ``revise`` calls); measure a picked threshold with
``bench_refine.py --variants``.

    python benchmarks/sweep_stop.py --data D --seed 11 --mode rgbd [--views N] [--thresholds 2,5,10]
    python benchmarks/sweep_stop.py --trace benchmarks/out/sweep_stop_trace.npz   # re-analyse

Writes NAME.json / NAME.md and NAME_trace.npz (the poses) under --out.
"""
from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace

import numpy as np
import torch
from _report import write_report

import cir
from cir.data.bop import BopDataset
from cir.data.results import PoseEstimate
from cir.data.synth import generate
from cir.eval import score_estimates
from cir.refine.dataset import make_refiner, refine_estimates
from cir.data.perturb import perturbed_ground_truth


class RecordingEstimator:
    """Passes every call to ``inner`` and keeps the pose each ``revise`` is given."""

    def __init__(self, inner):
        self._inner = inner
        self.poses: list[np.ndarray] = []

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def revise(self, state, G, *args, **kwargs):
        self.poses.append(G.detach().to("cpu", torch.float64).numpy().copy())
        return self._inner.revise(state, G, *args, **kwargs)


def largest_motion_mm(G0: np.ndarray, G1: np.ndarray, points: np.ndarray) -> float:
    """The largest distance in mm any model point moves from pose G0 to G1 (4x4 each)."""
    d = points @ (G1[:3, :3] - G0[:3, :3]).T + (G1[:3, 3] - G0[:3, 3])
    return float(1e3 * np.linalg.norm(d, axis=1).max())


def record(args) -> tuple[BopDataset, dict]:
    root = args.data
    if not os.path.isfile(os.path.join(root, "test_targets_bop19.json")):
        generate(root, scenes=args.scenes, images=args.images, seed=args.seed, progress=False)
    ds = BopDataset(root)
    init = perturbed_ground_truth(ds, seed=args.noise_seed)
    objects = cir.Objects(ds.load_objects())
    refiner = make_refiner(objects, weights=args.method, preset="default")
    if args.views is not None:
        refiner.configure(num_views=args.views)
    refiner.configure(stop_mm=None, skip_mm=None)  # the sweep needs every loop of the schedule
    rgb = args.mode == "rgb"
    setup = refiner.setup(rgb)
    recorder = RecordingEstimator(setup.estimator)
    refiner._modes[rgb] = replace(setup, estimator=recorder)
    outer, inner = setup.config.outer_loops, setup.config.inner_loops
    rows: list[dict] = []

    def sink(refined: list) -> None:  # one image's estimates, in the order they were refined
        n = len(refined) * outer * inner
        got, recorder.poses[:] = recorder.poses[:n], recorder.poses[n:]
        if len(got) != n:
            raise RuntimeError(f"sweep_stop: {len(got)} revise calls for {len(refined)} objects, expected {n}")
        for k, e in enumerate(refined):
            steps = np.stack([g[0] for g in got[k * outer * inner:(k + 1) * outer * inner]])
            rows.append({"scene_id": e.scene_id, "im_id": e.im_id, "obj_id": e.obj_id, "steps": steps,
                         "final": np.asarray(e.pose, np.float64), "score": e.score, "time": e.time})

    start = time.perf_counter()
    run = refine_estimates(ds, init, refiner, mode=args.mode, progress=False, report=lambda m: None, sink=sink)
    wall = time.perf_counter() - start
    trace = {
        "scene_id": np.array([r["scene_id"] for r in rows]), "im_id": np.array([r["im_id"] for r in rows]),
        "obj_id": np.array([r["obj_id"] for r in rows]), "steps": np.stack([r["steps"] for r in rows]),
        "final": np.stack([r["final"] for r in rows]), "score": np.array([r["score"] for r in rows]),
        "time": np.array([r["time"] for r in rows]), "outer_loops": outer, "inner_loops": inner,
        "root": root, "mode": args.mode, "views": setup.config.views_for(rgb), "noise_seed": args.noise_seed,
        "s_per_object": run.timings.get("total", 0.0) / max(run.objects, 1), "wall_s": wall,
    }
    return ds, trace


def stopped(trace: dict, points: dict, criterion: str, X: float) -> tuple[list[np.ndarray], np.ndarray]:
    """Each object's final pose and outer loops run when outer loop k stops it at X mm."""
    outer, inner = int(trace["outer_loops"]), int(trace["inner_loops"])
    m = inner if criterion == "outer" else int(criterion[len("last"):])
    poses, loops = [], np.full(len(trace["final"]), outer)
    for i, (steps, final, obj) in enumerate(zip(trace["steps"], trace["final"], trace["obj_id"])):
        chosen = final
        for k in range(outer - 1):  # the last loop has nothing after it to skip
            end = steps[(k + 1) * inner]  # the pose after loop k's last iteration
            if largest_motion_mm(steps[(k + 1) * inner - m], end, points[int(obj)]) < X:
                chosen, loops[i] = end, k + 1
                break
        poses.append(chosen)
    return poses, loops


def analyse(ds: BopDataset, trace: dict, thresholds: list[float], criteria: list[str]) -> list[dict]:
    models = ds.load_objects()
    pts = {int(o): np.asarray(models[int(o)].points, np.float64) for o in set(trace["obj_id"].tolist())}  # the Refiner's

    def scored(poses) -> dict:
        est = [PoseEstimate(int(s), int(im), int(o), np.asarray(p), float(sc), float(t))
               for s, im, o, p, sc, t in zip(trace["scene_id"], trace["im_id"], trace["obj_id"], poses,
                                             trace["score"], trace["time"])]
        sc = score_estimates(ds, est)
        return {"ar": sc.average_recall, **{f"ar_{k}": sc.average_recall_of(k) for k in sc.tables}}

    outer = int(trace["outer_loops"])
    rows = [{"criterion": "none", "threshold_mm": None, "outer_loops_per_object": float(outer), "time_share": 1.0,
             **scored(list(trace["final"]))}]
    for c in criteria:
        for X in thresholds:
            poses, loops = stopped(trace, pts, c, X)
            rows.append({"criterion": c, "threshold_mm": X, "outer_loops_per_object": float(loops.mean()),
                         "time_share": float(loops.mean() / outer),
                         "stopped_after": {str(k): int((loops == k).sum()) for k in range(1, outer + 1)},
                         **scored(poses)})
            r = rows[-1]
            print(f"{c:7s} {X:6.1f} mm  AR {r['ar']:.4f}  outer loops/object {r['outer_loops_per_object']:.2f}", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="the cir synth test set (made here if missing)")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--images", type=int, default=5)
    ap.add_argument("--noise-seed", type=int, default=0)
    ap.add_argument("--method", default="small-synth")
    ap.add_argument("--mode", choices=("rgbd", "rgb"), default="rgbd")
    ap.add_argument("--views", type=int, default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--thresholds", default="1,2,3,5,7,10,15,20,30")
    ap.add_argument("--criteria", default="outer,last3,last5")
    ap.add_argument("--trace", default=None, help="re-analyse this NAME_trace.npz instead of refining")
    ap.add_argument("--name", default="sweep_stop")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "out"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    thresholds = [float(x) for x in args.thresholds.split(",")]
    criteria = args.criteria.split(",")
    for c in criteria:
        if c != "outer" and not (c.startswith("last") and c[4:].isdigit() and int(c[4:]) >= 1):
            raise SystemExit(f"--criteria: {c!r} is neither 'outer' nor 'lastM' (M >= 1)")
    if args.trace:
        trace = dict(np.load(args.trace, allow_pickle=False))
        ds = BopDataset(str(trace["root"]))
    else:
        if args.data is None:
            raise SystemExit("sweep_stop: give --data (a cir synth test set) or --trace")
        ds, trace = record(args)
        os.makedirs(args.out, exist_ok=True)
        np.savez_compressed(os.path.join(args.out, f"{args.name}_trace.npz"), **trace)
    inner = int(trace["inner_loops"])
    for c in criteria:
        if c != "outer" and int(c[4:]) > inner:
            raise SystemExit(f"--criteria: {c!r} needs more than the {inner} inner iterations per outer loop")
    rows = analyse(ds, trace, thresholds, criteria)
    header = ("| criterion | threshold mm | AR | VSD | MSSD | MSPD | outer loops / object | time share |\n"
              "|---|---|---|---|---|---|---|---|")
    lines = [header] + [
        f"| {r['criterion']} | {'-' if r['threshold_mm'] is None else r['threshold_mm']:} | **{r['ar']:.4f}** | "
        f"{r['ar_vsd']:.4f} | {r['ar_mssd']:.4f} | {r['ar_mspd']:.4f} | {r['outer_loops_per_object']:.2f} | "
        f"{r['time_share']:.2f} |" for r in rows]
    table = "\n".join(lines)
    print(table)
    result = {"dataset": str(trace["root"]), "mode": str(trace["mode"]), "views": int(trace["views"]),
              "schedule": [int(trace["outer_loops"]), inner], "objects": len(trace["final"]),
              "s_per_object_full_schedule": float(trace["s_per_object"]), "torch": torch.__version__,
              "cir": cir.__version__, "rows": rows}
    write_report(args.out, args.name, result, "Adaptive outer loops swept from one run", table)


if __name__ == "__main__":
    main()
