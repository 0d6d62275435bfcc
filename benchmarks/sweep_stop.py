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

A threshold is in millimetres (``--thresholds``) or in percent of each object's diameter
(``--diameter-thresholds``): the recall's error bounds scale with the diameter, a large object's
update jitters by more millimetres than a small one's. ``time share`` is the share of outer
loops run; ``cost share`` weighs each loop by its views (a revise costs about one GRU step per
view: with 3/3/7 views the last loop costs as much as the first two together). Measure a picked
threshold with ``bench_refine.py --variants``.

    python benchmarks/sweep_stop.py --data D --seed 11 --mode rgbd [--set FIELD:VALUE,...] [--thresholds 2,5,10]
    python benchmarks/sweep_stop.py --trace benchmarks/out/sweep_stop_trace.npz   # re-analyse

Writes NAME.json / NAME.md and NAME_trace.npz (the poses) under --out.
"""
from __future__ import annotations

import argparse
import os
import platform
import shlex
import sys
import time
from dataclasses import replace

import numpy as np
import torch
from _dataset import add_dataset_arguments, held_size, open_test_set
from _report import schedule_text, write_report
from bench_refine import parse_variants, set_estimator_fields, split_estimator_fields

import cir
from cir.data.bop import BopDataset
from cir.data.results import PoseEstimate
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


def _command() -> str:
    return " ".join(["python", "benchmarks/sweep_stop.py", *map(shlex.quote, sys.argv[1:])])


def largest_motion_mm(G0: np.ndarray, G1: np.ndarray, points: np.ndarray) -> float:
    """The largest distance in mm any model point moves from pose G0 to G1 (4x4 each)."""
    d = points @ (G1[:3, :3] - G0[:3, :3]).T + (G1[:3, 3] - G0[:3, 3])
    return float(1e3 * np.linalg.norm(d, axis=1).max())


def record(args) -> tuple[BopDataset, dict]:
    ds, dataset = open_test_set(args, prefix="cir_sweep_stop")
    root = ds.root
    init = perturbed_ground_truth(ds, seed=args.noise_seed)
    objects = cir.Objects(ds.load_objects())
    refiner = make_refiner(objects, weights=args.method, preset="default")
    config_changes, estimator_changes = split_estimator_fields(parse_variants(f"set={args.set}")["set"])
    if args.views is not None:
        config_changes["num_views"] = args.views
    refiner.configure(**config_changes)
    set_estimator_fields(refiner, estimator_changes)
    refiner.configure(stop_mm=None, skip_mm=None, skip_fraction=None)  # the sweep needs every loop of the schedule
    refiner.configure(object_batch=1, parallel_batches=False)  # one object per revise call, in order
    rgb = args.mode == "rgb"
    setup = refiner.setup(rgb)
    if not isinstance(setup.config.inner_loops, int):
        raise SystemExit(f"sweep_stop: inner_loops must be one count for every outer loop, got {setup.config.inner_loops}")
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
        "root": root, "mode": args.mode, "loop_views": np.array([v for v, _ in setup.config.loops(rgb)]),
        "noise_seed": args.noise_seed,
        "s_per_object": run.timings.get("total", 0.0) / max(run.objects, 1), "wall_s": wall,
        "command": _command(), "method": os.path.basename(args.method), "seed": dataset["seed"],
        "schedule": schedule_text({"outer_loops": outer, "inner_loops": inner, "views": setup.config.views_for(rgb),
                                   "crop_size": setup.config.crop_size}),
    }
    return ds, trace


def loop_views(trace: dict) -> np.ndarray:
    """Views per outer loop of a trace (older traces keep one count for every loop as ``views``)."""
    if "loop_views" in trace:
        return np.asarray(trace["loop_views"], int).reshape(-1)
    return np.full(int(trace["outer_loops"]), int(trace["views"]))


def stopped(trace: dict, points: dict, criterion: str, X: float,
            diameters: dict | None = None) -> tuple[list[np.ndarray], np.ndarray]:
    """Each object's final pose and outer loops run when outer loop k stops it at X mm, or with
    ``diameters`` ({obj_id: metres}) at X % of the object's diameter."""
    outer, inner = int(trace["outer_loops"]), int(trace["inner_loops"])
    m = inner if criterion == "outer" else int(criterion[len("last"):])
    poses, loops = [], np.full(len(trace["final"]), outer)
    for i, (steps, final, obj) in enumerate(zip(trace["steps"], trace["final"], trace["obj_id"])):
        limit = X if diameters is None else X / 100 * 1e3 * diameters[int(obj)]
        chosen = final
        for k in range(outer - 1):  # the last loop has nothing after it to skip
            end = steps[(k + 1) * inner]  # the pose after loop k's last iteration
            if largest_motion_mm(steps[(k + 1) * inner - m], end, points[int(obj)]) < limit:
                chosen, loops[i] = end, k + 1
                break
        poses.append(chosen)
    return poses, loops


def cost_share(loops: np.ndarray, views: np.ndarray) -> float:
    """The mean share of the full schedule's view-iterations run, when object i runs its first loops[i] loops."""
    cumulative = np.concatenate([[0], np.cumsum(views)])
    return float(np.mean(cumulative[loops] / cumulative[-1]))


def threshold_text(row: dict) -> str:
    return "-" if row["threshold"] is None else f"{row['threshold']:g} {row['unit']}"


def analyse(ds: BopDataset, trace: dict, thresholds: list[float], criteria: list[str],
            diameter_thresholds: list[float] = ()) -> list[dict]:
    models = ds.load_objects()
    ids = set(trace["obj_id"].tolist())
    pts = {int(o): np.asarray(models[int(o)].points, np.float64) for o in ids}  # the Refiner's
    diameters = {int(o): float(models[int(o)].diameter) for o in ids}
    views = loop_views(trace)

    def scored(poses) -> dict:
        est = [PoseEstimate(int(s), int(im), int(o), np.asarray(p), float(sc), float(t))
               for s, im, o, p, sc, t in zip(trace["scene_id"], trace["im_id"], trace["obj_id"], poses,
                                             trace["score"], trace["time"])]
        sc = score_estimates(ds, est)
        return {"ar": sc.average_recall, **{f"ar_{k}": sc.average_recall_of(k) for k in sc.tables}}

    outer = int(trace["outer_loops"])
    rows = [{"criterion": "none", "threshold": None, "unit": None, "outer_loops_per_object": float(outer),
             "time_share": 1.0, "cost_share": 1.0, **scored(list(trace["final"]))}]
    sweeps = [(X, "mm") for X in thresholds] + [(X, "% diameter") for X in diameter_thresholds]
    for c in criteria:
        for X, unit in sweeps:
            poses, loops = stopped(trace, pts, c, X, diameters if unit != "mm" else None)
            rows.append({"criterion": c, "threshold": X, "unit": unit, "outer_loops_per_object": float(loops.mean()),
                         "time_share": float(loops.mean() / outer), "cost_share": cost_share(loops, views),
                         "stopped_after": {str(k): int((loops == k).sum()) for k in range(1, outer + 1)},
                         **scored(poses)})
            r = rows[-1]
            print(f"{c:7s} {X:6.1f} {unit:10s}  AR {r['ar']:.4f}  outer loops/object {r['outer_loops_per_object']:.2f}  "
                  f"cost share {r['cost_share']:.2f}", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_dataset_arguments(ap, seed=11)
    ap.add_argument("--noise-seed", type=int, default=0)
    ap.add_argument("--method", default="small-synth")
    ap.add_argument("--mode", choices=("rgbd", "rgb"), default="rgbd")
    ap.add_argument("--views", type=int, default=None, help="views in every outer loop (or num_views in --set)")
    ap.add_argument("--set", default="", help="schedule fields, FIELD:VALUE,... (as bench_refine --variants)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--thresholds", default="1,2,3,5,7,10,15,20,30", help="millimetres (empty: none)")
    ap.add_argument("--diameter-thresholds", default="", help="percent of each object's diameter, e.g. 0.5,1,2")
    ap.add_argument("--criteria", default="outer,last3,last5")
    ap.add_argument("--trace", default=None, help="re-analyse this NAME_trace.npz instead of refining")
    ap.add_argument("--name", default="sweep_stop")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "out"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    thresholds = [float(x) for x in args.thresholds.split(",") if x.strip()]
    diameter_thresholds = [float(x) for x in args.diameter_thresholds.split(",") if x.strip()]
    criteria = args.criteria.split(",")
    for c in criteria:
        if c != "outer" and not (c.startswith("last") and c[4:].isdigit() and int(c[4:]) >= 1):
            raise SystemExit(f"--criteria: {c!r} is neither 'outer' nor 'lastM' (M >= 1)")
    if args.trace:
        trace = dict(np.load(args.trace, allow_pickle=False))
        ds = BopDataset(str(trace["root"]))
    else:
        ds, trace = record(args)
        os.makedirs(args.out, exist_ok=True)
        np.savez_compressed(os.path.join(args.out, f"{args.name}_trace.npz"), **trace)
    inner = int(trace["inner_loops"])
    for c in criteria:
        if c != "outer" and int(c[4:]) > inner:
            raise SystemExit(f"--criteria: {c!r} needs more than the {inner} inner iterations per outer loop")
    rows = analyse(ds, trace, thresholds, criteria, diameter_thresholds)
    header = ("| criterion | threshold | AR | VSD | MSSD | MSPD | outer loops / object | time share | cost share |\n"
              "|---|---|---|---|---|---|---|---|---|")
    lines = [header] + [
        f"| {r['criterion']} | {threshold_text(r)} | "
        f"**{r['ar']:.4f}** | {r['ar_vsd']:.4f} | {r['ar_mssd']:.4f} | {r['ar_mspd']:.4f} | "
        f"{r['outer_loops_per_object']:.2f} | {r['time_share']:.2f} | {r['cost_share']:.2f} |" for r in rows]
    table = "\n".join(lines)
    print(table)
    recorded = lambda key, default=None: np.asarray(trace[key]).item() if key in trace else default  # noqa: E731
    result = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch_threads": args.threads,
                    "torch": torch.__version__, "cir": cir.__version__},
        "dataset": {"root": str(trace["root"]), **held_size(ds), "seed": recorded("seed", args.seed),
                    "noise_seed": int(trace["noise_seed"]), "objects": len(trace["final"])},
        "method": recorded("method"), "mode": str(trace["mode"]), "schedule": recorded("schedule"),
        "loop_views": loop_views(trace).tolist(), "s_per_object_full_schedule": float(trace["s_per_object"]),
        "command": _command(), "recorded_with": recorded("command"), "rows": rows,
    }
    write_report(args.out, args.name, result, "Adaptive outer loops swept from one run", table)


if __name__ == "__main__":
    main()
