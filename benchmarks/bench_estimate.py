"""Pose estimation from detections, no initial pose, on a ``cir synth`` test set of held-out objects.

Targets (on a 2-core x86-64 CPU, one thread): RGB-D average recall (mean of
VSD, MSSD, MSPD recall) >= 0.6 with the shipped model from noisy ground-truth-derived detections;
DIS beside it; s/image split per stage (hypotheses, scoring, refine, final); the full hypothesis
count against fewer; top-1 against top-k.

The test set is bench_refine's (``cir synth --seed 7``, 2 scenes x 5 images: objects the shipped
model never saw, it trained on seed 1000). The detections come from its ground truth through
:func:`cir.data.noisy_detections.noisy_detections` (boxes jittered by 5 % per edge, masks
eroded or dilated by up to 3 px, 5 % missed, 0.3 false positives per image), then the targets
filter (``test_targets_bop19.json``), as ``cir estimate`` does. Nothing else of the ground truth
is used before scoring.

Every run refines the top k hypotheses of each detection; from the same run come the "top-1"
pick (the refinement of the best-scored hypothesis alone; all objects refine independently in
the batch, so it is what ``--refine-top 1`` gives, without its time) and the "unrefined" pick
(the best hypothesis before refinement). Rows marked "run" are measured runs. ``--accept-sweep``
adds, from the same funnel run, the picks each ``accept_score`` would give.

    python benchmarks/bench_estimate.py --configs dis:rgbd:600:4,dis:rgbd:150:4 [--name NAME]

A config is METHOD:MODE:HYPOTHESES:TOP_K[:FINE_TOP[:APPEARANCE[:START[:ACCEPT[:FINE[:KEEP[:COARSE]]]]]]], METHOD ``dis``, a shipped
model's name or a checkpoint. With FINE_TOP the estimate is a funnel: DIS (``--coarse-preset``)
refines the TOP_K hypotheses, the render agreement re-scores them and METHOD refines the best
FINE_TOP, from DIS's pose or (START ``hypothesis``) from the hypothesis it was picked by.
APPEARANCE is the estimator's ``appearance_weight`` (default its own; 0: masks and depth only);
ACCEPT its ``accept_score`` (a detection whose DIS result agrees at least this well skips METHOD;
``none``: never; default the estimator's, none under ``--accept-sweep``); FINE ``funnel`` (default)
runs METHOD on the estimator's funnel schedule (``funnel;outer_loops=1``: with that change), ``refiner`` on
``--preset`` as it is; KEEP the estimator's
``coarse_keep`` (DIS's later loops refine only the KEEP best after its first; ``all``: every one; default
the estimator's); COARSE
``;``-separated FIELD=VALUE changes of this config's DIS schedule, after ``--coarse-set`` (``num_views=3x7``).

Besides AR, each row reports, on the objects whose shape is symmetric but whose texture is not
(procedural textured superquadrics and solids of revolution; a ``heldout_meshes.py`` set's list),
the share of detections whose rotation is within 15 degrees of the truth, symmetries ignored:
what only appearance can get right.
Prints a table, writes benchmarks/out/NAME.json and .md.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import time

import numpy as np
import torch
from _dataset import add_dataset_arguments, open_test_set
from _report import write_report

import cir
from cir.data.bop import BopDataset
from cir.data.results import PoseEstimate
from cir.estimate.cli_estimate import parse_accept_score, parse_coarse_keep
from cir.estimate.dataset import estimate_dataset
from cir.data.detections import filter_detections
from cir.estimate.estimator import STAGES, Estimator, funnel_schedule
from cir.data.noisy_detections import noisy_detections
from cir.eval import score_estimates
from cir.refine.dataset import make_refiner
from cir.refine.presets import parse_overrides


def _picks(run, k):
    """Estimates of the run's final pick, its top-1 and its unrefined best hypothesis."""
    final, top1, unrefined = [], [], []
    for (scene_id, im_id), out in run.outputs.items():
        for i, obj_id in enumerate(out.obj_ids):
            final.append(PoseEstimate(scene_id, im_id, obj_id, out.poses[i], float(out.scores[i])))
            if out.refined_poses is not None and np.all(np.isfinite(out.refined_poses[i, 0])):
                s = out.refined_scores[i, 0]
                top1.append(PoseEstimate(scene_id, im_id, obj_id, out.refined_poses[i, 0], float(s) if np.isfinite(s) else 0.0))
            unrefined.append(PoseEstimate(scene_id, im_id, obj_id, out.initial_poses[i, 0], float(out.hypothesis_scores[i, 0])))
    return final, top1, unrefined


def _accepted(run, threshold: float):
    """Estimates as ``accept_score=threshold`` would give them, from a funnel run without it: a
    detection whose best coarse result agrees at least this well keeps that result (the estimator's
    pick then, tests/test_estimate_funnel.py); the others keep the run's refined pick. Also the share
    of detections that would skip the refiner."""
    out_estimates, kept, total = [], 0, 0
    for (scene_id, im_id), out in run.outputs.items():
        for i, obj_id in enumerate(out.obj_ids):
            total += 1
            s = out.coarse_scores[i] if out.coarse_scores is not None else np.full(1, np.nan)
            if np.isfinite(s).any() and np.nanmax(s) >= threshold:
                j = int(np.nanargmax(s))
                kept += 1
                out_estimates.append(PoseEstimate(scene_id, im_id, obj_id, out.coarse_poses[i, j], float(s[j])))
            else:
                out_estimates.append(PoseEstimate(scene_id, im_id, obj_id, out.poses[i], float(out.scores[i])))
    return out_estimates, kept / max(total, 1)


def _schedule_fields(config) -> dict:
    """The loops of a schedule, as the JSON keeps them."""
    return {"outer_loops": config.outer_loops, "inner_loops": config.inner_loops, "num_views": config.num_views,
            "crop_size": config.crop_size}


def shape_symmetric_textured(root: str, seed: int) -> set[int]:
    """obj_ids whose shape is symmetric and texture is not: a heldout_meshes.py set's list, or the
    textured superquadrics and solids of revolution of a ``cir synth`` procedural set of ``seed``."""
    listed = os.path.join(root, "shape_symmetric_textured.json")
    if os.path.isfile(listed):
        with open(listed) as f:
            return set(json.load(f))
    from cir.data.procedural import procedural_objects

    n = len(BopDataset(root).obj_ids)
    return {i for i, o in procedural_objects(n, seed=seed).items()
            if o.info.get("textured") and o.info.get("kind") in ("superquadric", "revolution")}


def rotations_within(ds, estimates, obj_ids: set[int], degrees: float) -> dict:
    """Share of the estimates of ``obj_ids`` whose rotation is within ``degrees`` of their nearest
    ground-truth instance's (symmetries ignored), and their count."""
    gt = {}
    for im in ds.images():
        for inst in im.instances:
            gt.setdefault((im.scene_id, im.im_id, inst.obj_id), []).append(inst.pose)
    errors = []
    for e in estimates:
        poses = gt.get((e.scene_id, e.im_id, e.obj_id))
        if e.obj_id not in obj_ids or not poses:
            continue
        cos = [(np.trace(np.asarray(p)[:3, :3].T @ np.asarray(e.pose)[:3, :3]) - 1) / 2 for p in poses]
        errors.append(np.degrees(np.arccos(np.clip(max(cos), -1, 1))))
    return {"share": float(np.mean(np.array(errors) < degrees)) if errors else float("nan"), "count": len(errors)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_dataset_arguments(ap, seed_help="synthetic data seed (7: bench_refine's held-out set)")
    ap.add_argument("--det-seed", type=int, default=0, help="seed of the detection noise")
    ap.add_argument("--configs", default="dis:rgbd:600:4", help="comma-separated METHOD:MODE:HYPOTHESES:TOP_K")
    ap.add_argument("--max-images", type=int, default=0, help="only the first N target images (0: all)")
    ap.add_argument("--preset", default="default", help="the refiner's preset")
    ap.add_argument("--coarse-preset", default="fast", help="the funnel's DIS refiner's preset")
    ap.add_argument("--set", dest="schedule", action="append", default=[], metavar="FIELD=VALUE",
                    help="change the refiner's schedule (as cir estimate --set); repeatable")
    ap.add_argument("--coarse-set", dest="coarse_schedule", action="append", default=[], metavar="FIELD=VALUE",
                    help="change the funnel's DIS refiner's schedule; repeatable")
    ap.add_argument("--accept-sweep", default="", metavar="T1,T2,...",
                    help="a funnel run without ACCEPT also reports, from its own outputs, the picks that accept_score "
                         "T would give, with the share of detections that skip the refiner and the time per image "
                         "less that share of the refine stage (an estimate, marked so)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--name", default="bench_estimate")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "out"))
    args = ap.parse_args()
    args.flags = _flags(ap, args)
    thresholds = parse_thresholds(args.accept_sweep) if args.accept_sweep else []  # checked before any run
    check_configs(args.configs)
    torch.set_num_threads(args.threads)

    ds, dataset = open_test_set(args)
    root = dataset["root"]
    dets = filter_detections(noisy_detections(ds, seed=args.det_seed), targets=ds.targets)
    keys = sorted({(d.scene_id, d.im_id) for d in dets})
    if args.max_images:
        # a budgeted run: the first N target images, scored on their own targets only
        keys = keys[: args.max_images]
        dets = [d for d in dets if (d.scene_id, d.im_id) in set(keys)]
        ds.__dict__["targets"] = [t for t in ds.targets if (t["scene_id"], t["im_id"]) in set(keys)]
    objects = cir.Objects(ds.load_objects())
    rows = []
    symmetric = shape_symmetric_textured(root, args.seed)
    for config in args.configs.split(","):
        method, mode, n_hyp, k, *funnel = config.split(":")
        n_hyp, k = int(n_hyp), int(k)
        refiner = (make_refiner(objects, flow="dis", preset=args.preset, schedule=args.schedule) if method == "dis"
                   else make_refiner(objects, weights=method, preset=args.preset, schedule=args.schedule))
        options = {"coarse": None}  # no funnel unless FINE_TOP is given
        if funnel and funnel[0]:
            own = funnel[6].split(";") if len(funnel) > 6 and funnel[6] else []
            coarse = make_refiner(objects, flow="dis", preset=args.coarse_preset, schedule=args.coarse_schedule + own)
            options = dict(coarse=coarse, fine_top=int(funnel[0]))
            if thresholds:  # the sweep needs every detection refined
                options["accept_score"] = None
        if len(funnel) > 1 and funnel[1]:
            options["appearance_weight"] = float(funnel[1])
        if len(funnel) > 2 and funnel[2]:
            options["fine_start"] = funnel[2]
        if len(funnel) > 3 and funnel[3]:
            options["accept_score"] = None if funnel[3] == "none" else float(funnel[3])
        if funnel and funnel[0]:  # as cir estimate: the fields given with --set stay the user's
            fine, *changes = (funnel[4] if len(funnel) > 4 and funnel[4] else "funnel").split(";")
            own = parse_overrides(changes, "FINE")
            options["fine_schedule"] = (funnel_schedule(parse_overrides(args.schedule)) | own) if fine == "funnel" else None
            if len(funnel) > 5 and funnel[5]:
                options["coarse_keep"] = parse_coarse_keep(funnel[5])
        est = Estimator(objects=objects, refiner=refiner, hypotheses=n_hyp, refine_top=k, **options)
        load0 = os.getloadavg()[0]
        start = time.perf_counter()
        run = estimate_dataset(ds, dets, est, mode=mode, progress=True, report=print, keep_outputs=True)
        wall = time.perf_counter() - start
        load1 = os.getloadavg()[0]
        n_img = max(run.images, 1)
        final, top1, unrefined = _picks(run, k)
        per_stage = {s: run.timings.get(s, 0.0) / n_img for s in STAGES}
        n_det = len(final)
        hyps = [len(est.grid_for(o)) for o in sorted({d.obj_id for d in dets})]
        picks = [(f"top-{k}", final, None), ("top-1 (same run)", top1, None), ("unrefined best", unrefined, None)]
        if est.coarse is not None and est.accept_score is None:
            for t in thresholds:
                ests, share = _accepted(run, t)
                picks.append((f"accept >= {t:g} (same run)", ests, share))
        for pick, ests, skipped in picks:
            if pick == "top-1 (same run)" and k == 1:
                continue
            if not ests:
                continue
            sc = score_estimates(ds, ests)
            measured = pick == f"top-{k}"
            row = {
                "method": os.path.basename(method), "mode": mode, "hypotheses": n_hyp,
                "hypotheses_after_symmetry": [min(hyps), max(hyps)], "refine_top": k, "pick": pick,
                "fine_top": est.fine_top if est.coarse is not None else None,
                "appearance_weight": est.appearance_weight, "fine_start": est.fine_start,
                "accept_score": est.accept_score, "fine_schedule": est.fine_schedule, "coarse_keep": est.coarse_keep,
                "coarse_schedule": _schedule_fields(est.coarse.setup(mode == "rgb").config) if est.coarse else None,
                "symmetric_textured_within_15deg": rotations_within(ds, ests, symmetric, 15.0),
                "measured_time": measured, "images": run.images, "detections": n_det, "targets": sc.targets_count,
                "ar": sc.average_recall, **{f"ar_{m}": sc.average_recall_of(m) for m in sc.tables},
                "s_per_image": (run.timings.get("total", 0.0) / n_img) if measured else None,
                "wall_s_per_image": wall / n_img if measured else None,
                **({f"s_{s}_per_image": v for s, v in per_stage.items()} if measured else {}),
                "loadavg_start": load0, "loadavg_end": load1,
            }
            if skipped is not None:
                row["skipped_refiner_share"] = skipped
                row["estimated_s_per_image"] = (run.timings.get("total", 0.0) - skipped * run.timings.get("refine", 0.0)) / n_img
            rows.append(row)
            t = f"{row['s_per_image']:.2f} s/image" if measured else "(from the same run)"
            if skipped is not None:
                t = f"skips the refiner for {skipped:.2f}, about {row['estimated_s_per_image']:.2f} s/image (estimated)"
            sym = row["symmetric_textured_within_15deg"]
            print(f"{method:12s} {mode:5s} {n_hyp:4d} hyp top-{k} fine {row['fine_top']} app {est.appearance_weight:g} "
                  f"{pick:18s} AR {row['ar']:.3f}  sym<15 {sym['share']:.2f} ({sym['count']})  {t}  "
                  f"(load {load0:.1f}-{load1:.1f})", flush=True)
        report(args, dataset, dets, keys, rows, final=False)

    report(args, dataset, dets, keys, rows, final=True)


def report(args, dataset: dict, dets: list, keys: list, rows: list[dict], final: bool) -> None:
    """Writes the JSON and table of the rows so far: a run stopped midway keeps its finished configs."""
    header = ("| method | mode | hypotheses | refined | pick | AR | VSD | MSSD | MSPD | s/image | hypotheses | scoring | "
              "refine | final |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    lines = [header]
    for r in rows:
        lo, hi = r["hypotheses_after_symmetry"]
        hyp = f"{r['hypotheses']} ({lo}-{hi} after symmetry)" if lo != hi or lo != r["hypotheses"] else str(r["hypotheses"])
        if r["measured_time"]:
            times = (f"{r['s_per_image']:.2f} | {r['s_hypotheses_per_image']:.3f} | {r['s_scoring_per_image']:.2f} | "
                     f"{r['s_refine_per_image']:.2f} | {r['s_final_per_image']:.3f}")
        else:
            times = "— | — | — | — | —"
        lines.append(f"| {r['method']} | {r['mode']} | {hyp} | top {r['refine_top']} | {r['pick']} | **{r['ar']:.3f}** | "
                     f"{r['ar_vsd']:.2f} | {r['ar_mssd']:.2f} | {r['ar_mspd']:.2f} | {times} |")
    table = "\n".join(lines)
    if final:
        print(table)
    result = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                    "torch": torch.__version__, "cir": cir.__version__},
        "dataset": {**dataset, "det_seed": args.det_seed, "detections": len(dets), "images": len(keys), "preset": args.preset},
        "command": "python benchmarks/bench_estimate.py " + " ".join(args.flags),
        "rows": rows,
    }
    write_report(args.out, args.name, result, "Pose estimation from noisy detections (held-out objects)", table)


FINE_SCHEDULES = ("funnel", "refiner")


def check_configs(spec: str) -> None:
    """SystemExit naming a config whose ACCEPT or FINE field is not valid (before any run)."""
    for config in spec.split(","):
        fields = config.split(":")
        if len(fields) < 4:
            raise SystemExit(f"--configs: {config!r} is not METHOD:MODE:HYPOTHESES:TOP_K[:...]")
        if len(fields) > 7 and fields[7]:
            try:
                parse_accept_score(fields[7])
            except ValueError:
                raise SystemExit(f"--configs: {config!r}: ACCEPT must be a number in [0, 1] or 'none'") from None
        if len(fields) > 8 and fields[8]:
            fine, *changes = fields[8].split(";")
            if fine not in FINE_SCHEDULES or (changes and fine != "funnel"):
                raise SystemExit(f"--configs: {config!r}: FINE must be one of {', '.join(FINE_SCHEDULES)}, "
                                 f"funnel with ;FIELD=VALUE changes")
            try:
                parse_overrides(changes, "FINE")
            except ValueError as err:
                raise SystemExit(f"--configs: {config!r}: {err}") from None
        if len(fields) > 9 and fields[9]:
            try:
                parse_coarse_keep(fields[9])
            except ValueError:
                raise SystemExit(f"--configs: {config!r}: KEEP must be an int >= 1, 'all' or 'auto'") from None
        if len(fields) > 9 and fields[9] and not fields[4]:
            raise SystemExit(f"--configs: {config!r}: KEEP needs a funnel (FINE_TOP)")
        if len(fields) > 10 and fields[10]:
            if not fields[4]:
                raise SystemExit(f"--configs: {config!r}: COARSE needs a funnel (FINE_TOP)")
            try:
                parse_overrides(fields[10].split(";"), "COARSE")
            except ValueError as err:
                raise SystemExit(f"--configs: {config!r}: {err}") from None


def parse_thresholds(spec: str) -> list[float]:
    """``'0.5,0.7'`` -> [0.5, 0.7]; each in [0, 1] (accept_score's range)."""
    try:
        values = [parse_accept_score(v, "--accept-sweep", allow_none=False) for v in spec.split(",") if v.strip()]
    except ValueError as err:
        raise SystemExit(f"{err} (a comma-separated list of thresholds)") from None
    if not values:
        raise SystemExit(f"--accept-sweep: no thresholds in {spec!r}")
    return values


def _flags(parser, args) -> list[str]:
    """The command line of this run, each option as given (a repeated one repeated)."""
    out = []
    for action in parser._actions:
        value = getattr(args, action.dest, None)
        if action.dest in ("help", "out") or value in (None, "", 0, []):
            continue
        for v in value if isinstance(value, list) else [value]:
            out.append(f"{action.option_strings[0]} {shlex.quote(str(v))}")  # a FINE's ';' stays one argument
    return out


if __name__ == "__main__":
    main()
