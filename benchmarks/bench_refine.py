"""Refinement accuracy and speed on a ``cir synth`` test set: DIS flow and learned models side by side.

Targets (on a 2-core x86-64 CPU):
  * RGB-D, default preset: BOP19 average recall (mean of VSD, MSSD, MSPD recall)
    from the initial ~0.3 to >= 0.6, with the paper's noise on the ground truth
    (Euler angles std 15 deg, translation std 1, 1, 5 cm); RGB reported beside it;
  * time per object below 1 s at the default preset, with per-stage timings
    (crop, render, flow, solve).

Times are wall-clock seconds per object (all objects of an image refine as one
batch), from ``cir.Refiner``'s stage timers. The machine's CPUs are shared with
other work; the load average at the start and end of each run is recorded. On a
loaded machine one torch thread was 4-5x faster than two in BD-PnP (spinning
OpenMP threads), hence ``--threads 1`` by default; ``--threads 1,2`` runs every
configuration at each count in turn and reports its time against the first count's
(the two-thread scaling). NNPACK, which runs the learned refiner's 3x3 convolutions
(``cir.model.conv``), fixes its thread pool at its first call: in one run, later thread
counts fall back to channels-last oneDNN. To time NNPACK at each count, run one count per
invocation.

    python benchmarks/bench_refine.py [--scenes 2] [--images 5] [--modes rgbd,rgb] [--presets default]
                                      [--methods dis,small-synth]

``--methods``: ``dis`` (training-free), a shipped model's name (``small-synth``)
or a checkpoint file. The objects of the default test set (seed 7) are not
those ``small-synth`` trained on (``cir synth --seed 1000``): held-out shapes.

Prints a table and writes benchmarks/out/bench_refine.json and .md (``--name`` renames them); each
row keeps the per-object recall after refinement (``ar_per_object_after``), every instance's
rotation and translation error before and after with its visible fraction (``instances``), and the
share within 5 deg and 10 mm by visible fraction (``good_by_visibility``).
"""
from __future__ import annotations

import argparse
import os
import platform
import shlex
import sys
import time

import torch
from _dataset import add_dataset_arguments, open_test_set
from _instances import by_visibility, instance_errors
from _report import schedule_text, write_report

import cir
from cir.eval import score_estimates
from cir.refine.dataset import make_refiner, refine_estimates
from cir.data.perturb import perturbed_ground_truth
from cir.refine.presets import parse_value

try:  # an install from before cir.model.conv (old against new, side by side)
    from cir.model.conv import winograd_available
except ImportError:
    def winograd_available() -> bool:
        return False

STAGES = ("crop", "render", "flow", "solve")
# variant fields set on the learned estimators (NetworkEstimator attributes), not on RefineConfig
ESTIMATOR_FIELDS = ("precision",)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_dataset_arguments(ap)
    ap.add_argument("--noise-seed", type=int, default=0)
    ap.add_argument("--modes", default="rgbd,rgb")
    ap.add_argument("--presets", default="default")
    ap.add_argument("--methods", default="dis", help="comma-separated: dis, a shipped model name, or a checkpoint")
    ap.add_argument("--views", type=int, default=None,
                    help="renders per object for every method (default: each preset's; small-synth 7 RGB-D and RGB, a checkpoint 7 / 13)")
    ap.add_argument("--variants", default=None,
                    help="schedule variants run side by side for every method, 'NAME=FIELD:VALUE,...;NAME=...' "
                         "(values: numbers, AxB, none, true/false) "
                         "(RefineConfig fields, and the learned estimators' precision:float32|bfloat16|mixed|auto; 'base=' is the "
                         "preset as it is), e.g. "
                         "'base=;fast=stop_mm:1,object_batch:1,crop_size:160x120'; NAME@METHOD=... runs for that "
                         "method only (METHOD as given in --methods, or its file name)")
    ap.add_argument("--winograd", choices=("auto", "on", "off"), default="auto",
                    help="the learned estimators' NNPACK 3x3 convolutions (NetworkEstimator.winograd; "
                         "auto: the estimator's default, on at float32 CPU inference)")
    ap.add_argument("--threads", default="1",
                    help="torch threads (1: the CPUs are shared, see below); a list such as '1,2' runs every "
                         "configuration at each count in turn and reports the time ratio to the first")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "out"))
    ap.add_argument("--name", default="bench_refine", help="the report's file name: OUT/NAME.json and .md")
    args = ap.parse_args()
    threads = parse_threads(args.threads)
    torch.set_num_threads(threads[0])

    ds, dataset = open_test_set(args)
    init = perturbed_ground_truth(ds, seed=args.noise_seed)
    objects = cir.Objects(ds.load_objects())
    t0 = time.perf_counter()
    before = score_estimates(ds, init)
    score_s = time.perf_counter() - t0
    rows = []
    variants = parse_variants(args.variants)
    methods = args.methods.split(",")
    runs = variant_runs(methods, variants)
    for method, preset, (variant, changes) in ((m, p, v) for m in methods
                                               for p in args.presets.split(",") for v in runs[m]):
        for mode, nthreads in ((m, t) for m in args.modes.split(",") for t in threads):
            torch.set_num_threads(nthreads)
            refiner = (make_refiner(objects, flow="dis", preset=preset) if method == "dis"
                       else make_refiner(objects, weights=method, preset=preset))
            if args.views is not None:
                refiner.configure(num_views=args.views)
            config_changes, estimator_changes = split_estimator_fields(changes)
            refiner.configure(**config_changes)
            if args.winograd != "auto":
                estimator_changes["winograd"] = args.winograd == "on"
            set_estimator_fields(refiner, estimator_changes)
            load0 = os.getloadavg()[0]
            start = time.perf_counter()
            run = refine_estimates(ds, init, refiner, mode=mode, progress=False, report=lambda m: None)
            wall = time.perf_counter() - start
            load1 = os.getloadavg()[0]
            after = score_estimates(ds, run.estimates)
            n = max(run.objects, 1)
            used = refiner.setup(mode == "rgb")  # a shipped RGB-D model hands RGB images to DIS
            instances = instance_errors(ds, init, run.estimates, objects)
            row = {
                "method": os.path.basename(method) + (" (-> dis)" if used.fallback else ""), "mode": mode, "preset": preset,
                "variant": variant, "threads": nthreads, "objects": run.objects, "images": run.images, "skipped": run.skipped,
                "config": {k: getattr(used.config, k, None) for k in ("outer_loops", "inner_loops", "solver_steps",
                                                                "crop_size", "early_crop_size", "stop_mm", "skip_mm", "skip_fraction", "skip_window",
                                                                "object_batch", "parallel_batches", "coarse_loops")}
                | {"winograd": args.winograd, "precision": getattr(used.estimator, "precision", None)}
                | {"views": used.config.views_for(mode == "rgb")},
                "iterations_per_object": run.iterations / n,
                "ar_before": before.average_recall, "ar_after": after.average_recall,
                **{f"ar_{m}_before": before.average_recall_of(m) for m in before.tables},
                **{f"ar_{m}_after": after.average_recall_of(m) for m in after.tables},
                "ar_per_object_after": {str(k): v["average"] for k, v in after.per_object().items()},
                "good_by_visibility": by_visibility(instances),
                "instances": instances,
                "targets": after.per_target(),  # each target's share of ar_after: compare_ar.py pairs two rows
                "s_per_object": run.timings.get("total", 0.0) / n,
                "wall_s_per_object": wall / n,
                **{f"s_{k}_per_object": run.timings.get(k, 0.0) / n for k in STAGES},
                "loadavg_start": load0, "loadavg_end": load1,
            }
            rows.append(row)
            print(f"{row['method']:12s} {variant:8s} {mode:5s} {preset:8s} {nthreads} thr AR {row['ar_before']:.3f} -> {row['ar_after']:.3f}  "
                  f"{row['s_per_object']:.3f} s/object  (load {load0:.1f}-{load1:.1f})", flush=True)
            print("    within 5 deg and 10 mm, by visible fraction: " + ", ".join(
                f"{k} {v['good_before']:.2f}->{v['good_after']:.2f} of {v['instances']}"
                for k, v in row["good_by_visibility"].items() if v["instances"]), flush=True)

    for r in rows:  # time against the same configuration on the first thread count, and the first variant
        for key, same in (("time_vs_first_threads", ("method", "variant", "mode", "preset")),
                          ("time_vs_first_variant", ("method", "threads", "mode", "preset"))):
            first = next(q for q in rows if all(q[k] == r[k] for k in same))
            r[key] = r["s_per_object"] / max(first["s_per_object"], 1e-12)
    header = ("| method | variant | mode | preset | threads | time vs 1st variant | time vs 1st thread count | loops | objects "
              "| AR before | AR after | VSD | MSSD | MSPD | s/object | iterations/object | crop | render | flow | solve |\n"
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    lines = [header]
    for r in rows:
        lines.append(
            f"| {r['method']} | {r['variant']} | {r['mode']} | {r['preset']} | {r['threads']} | "
            f"{r['time_vs_first_variant']:.2f} | {r['time_vs_first_threads']:.2f} | {schedule_text(r['config'])} | "
            f"{r['objects']} | {r['ar_before']:.3f} | **{r['ar_after']:.3f}** | "
            f"{r['ar_vsd_before']:.2f}→{r['ar_vsd_after']:.2f} | {r['ar_mssd_before']:.2f}→{r['ar_mssd_after']:.2f} | "
            f"{r['ar_mspd_before']:.2f}→{r['ar_mspd_after']:.2f} | {r['s_per_object']:.3f} | "
            f"{r['iterations_per_object']:.1f} | {r['s_crop_per_object']:.3f} | "
            f"{r['s_render_per_object']:.3f} | {r['s_flow_per_object']:.3f} | {r['s_solve_per_object']:.3f} |")
    table = "\n".join(lines)
    print(table)
    result = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch_threads": threads,
                    "torch": torch.__version__, "cir": cir.__version__,
                    "nnpack": winograd_available()},  # the learned refiner's 3x3 convolutions (cir.model.conv)
        "dataset": {**dataset, "noise_seed": args.noise_seed, "targets": before.targets_count, "estimates": len(init)},
        "noise": {"euler_std_deg": 15.0, "translation_std_m": [0.01, 0.01, 0.05]},
        "scoring_s": score_s,
        "command": " ".join(["python", "benchmarks/bench_refine.py", *map(shlex.quote, sys.argv[1:])]),
        "rows": rows,
    }
    write_report(args.out, args.name, result, "Refinement on a cir synth test set (held-out objects)", table)


def parse_threads(spec: str) -> list[int]:
    """``'1,2'`` -> [1, 2]: distinct positive thread counts, in the order given."""
    try:
        counts = [int(v) for v in spec.split(",") if v.strip()]
    except ValueError:
        raise SystemExit(f"--threads: {spec!r} is not a comma-separated list of ints") from None
    if not counts or min(counts) < 1 or len(set(counts)) != len(counts):
        raise SystemExit(f"--threads: {spec!r} must list distinct thread counts >= 1")
    return counts


def split_estimator_fields(changes: dict) -> tuple[dict, dict]:
    """A variant's (RefineConfig fields, learned-estimator attributes such as ``precision``)."""
    return ({k: v for k, v in changes.items() if k not in ESTIMATOR_FIELDS},
            {k: v for k, v in changes.items() if k in ESTIMATOR_FIELDS})


def set_estimator_fields(refiner, fields: dict) -> None:
    """Set attributes such as ``precision`` on the refiner's learned estimators (DIS has none of them)."""
    for estimator in (refiner.setup(False).estimator, refiner.setup(True).estimator):
        for key, value in fields.items():
            if hasattr(estimator, key):
                setattr(estimator, key, value)


def variant_runs(methods: list[str], variants: dict[str, dict]) -> dict[str, list[tuple[str, dict]]]:
    """Per method, its (variant name, changes): every unscoped variant, and those named ``NAME@METHOD``
    for it. SystemExit, before any run, naming a scope that matches no method or a method left without one."""
    runs: dict[str, list[tuple[str, dict]]] = {m: [] for m in methods}
    for key, changes in variants.items():
        name, _, scope = key.partition("@")
        matched = [m for m in methods if not scope or scope in (m, os.path.basename(m))]
        if not matched:
            raise SystemExit(f"--variants: {key!r} names method {scope!r}, which is not in --methods {','.join(methods)}")
        for m in matched:
            runs[m].append((name, changes))
    empty = [m for m in methods if not runs[m]]
    if empty:
        raise SystemExit(f"--variants: no variant runs for method(s) {', '.join(empty)}")
    return runs


def parse_variants(spec: str | None) -> dict[str, dict]:
    """``'base=;fast=stop_mm:1,crop_size:160x120'`` -> {"base": {}, "fast": {"stop_mm": 1, "crop_size": (160, 120)}}.

    ``precision:bfloat16`` (an ESTIMATOR_FIELDS entry) keeps its value as text."""
    if not spec:
        return {"base": {}}
    out = {}
    for part in filter(None, (p.strip() for p in spec.split(";"))):
        name, _, fields = part.partition("=")
        if not name:
            raise SystemExit(f"--variants: {part!r} has no name (NAME=FIELD:VALUE,...)")
        changes = {}
        for item in filter(None, fields.split(",")):
            key, sep, value = item.partition(":")
            if not sep:
                raise SystemExit(f"--variants: {item!r} in {name!r} is not FIELD:VALUE")
            if key.strip() in ESTIMATOR_FIELDS:
                changes[key.strip()] = value.strip()
                continue
            changes[key.strip()] = parse_value(value)
        out[name] = changes
    return out


if __name__ == "__main__":
    main()
