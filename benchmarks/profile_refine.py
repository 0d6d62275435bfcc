"""Where the learned refiner's time goes: torch profiler operators and the network's phases, per object.

    python benchmarks/profile_refine.py --data D [--images 1] [--mode rgbd] [--model small-synth]
                                        [--set FIELD:VALUE,...] [--threads 1]

Refines the first ``--images`` images of a ``cir synth`` test set (the paper's noise on the
ground truth) once to warm up and once under ``torch.profiler``. Prints the loop's stage
timings, the network's phases (``begin``: features, pyramids and context once per outer loop;
``revise``: one GRU step per inner iteration, of which ``update`` is the update block) and the
top operators by self CPU time. ``--set`` changes schedule fields (and the estimator's ``precision``) as
``bench_refine.py --variants`` does; ``--shapes`` splits the operators by input shape. Writes benchmarks/out/profile_refine.json and .md.
"""
from __future__ import annotations

import argparse
import os
import time

import torch
from _report import write_report
from bench_refine import parse_variants, set_estimator_fields, split_estimator_fields

import cir
from cir.data.bop import BopDataset
from cir.model.estimator import NetworkEstimator
from cir.model.update import UpdateBlock
from cir.refine.dataset import make_refiner, refine_estimates
from cir.data.perturb import perturbed_ground_truth


class _Phases:
    """Adds up the seconds spent in a few methods (wrapped for the run, restored after)."""

    def __init__(self, targets: dict):
        self.targets, self.seconds, self._saved = targets, {k: 0.0 for k in targets}, {}

    def __enter__(self):
        for name, (owner, attr) in self.targets.items():
            original = getattr(owner, attr)
            self._saved[name] = original

            def timed(*a, _f=original, _n=name, **k):
                start = time.perf_counter()
                try:
                    return _f(*a, **k)
                finally:
                    self.seconds[_n] += time.perf_counter() - start

            setattr(owner, attr, timed)
        return self

    def __exit__(self, *exc):
        for name, (owner, attr) in self.targets.items():
            setattr(owner, attr, self._saved[name])


def main() -> None:
    from torch.profiler import ProfilerActivity, profile

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a cir synth test set (bench_refine.py --data)")
    ap.add_argument("--images", type=int, default=1)
    ap.add_argument("--mode", choices=("rgbd", "rgb"), default="rgbd")
    ap.add_argument("--model", default="small-synth")
    ap.add_argument("--set", default="", help="schedule fields, FIELD:VALUE,... (as bench_refine --variants)")
    ap.add_argument("--channels-last", choices=("auto", "on", "off"), default="auto",
                    help="the network estimator's convolution layout (auto: channels-last on the CPU)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--top", type=int, default=12)
    ap.add_argument("--shapes", action="store_true", help="group the operators by their input shapes too")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "out"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    ds = BopDataset(args.data)
    keys = set(ds.image_keys[: args.images])
    init = [e for e in perturbed_ground_truth(ds, seed=0) if (e.scene_id, e.im_id) in keys]
    refiner = make_refiner(cir.Objects(ds.load_objects()), weights=args.model)
    config_changes, estimator_changes = split_estimator_fields(parse_variants(f"set={args.set}")["set"])
    refiner.configure(**config_changes)
    channels_last = {"auto": None, "on": True, "off": False}[args.channels_last]
    set_estimator_fields(refiner, {**estimator_changes, "channels_last": channels_last})

    def run():
        return refine_estimates(ds, init, refiner, mode=args.mode, progress=False, report=lambda m: None)

    run()  # warm-up: weights converted, renderer contexts made
    phases = {"begin": (NetworkEstimator, "begin"), "revise": (NetworkEstimator, "revise"),
              "update": (UpdateBlock, "step")}
    with _Phases(phases) as timed, profile(activities=[ProfilerActivity.CPU], record_shapes=args.shapes) as prof:
        result = run()
    n = max(result.objects, 1)
    events = sorted(prof.key_averages(group_by_input_shape=args.shapes), key=lambda e: -e.self_cpu_time_total)
    total_us = sum(e.self_cpu_time_total for e in events)
    ops = [{"op": e.key, "self_s_per_object": e.self_cpu_time_total / 1e6 / n,
            "share": e.self_cpu_time_total / total_us, "calls": e.count}
           | ({"shapes": str(e.input_shapes)} if args.shapes else {}) for e in events[: args.top]]
    cfg = refiner.setup(args.mode == "rgb").config
    out = {
        "data": args.data, "images": args.images, "objects": result.objects, "mode": args.mode, "model": args.model,
        "config": {k: getattr(cfg, k) for k in ("outer_loops", "inner_loops", "solver_steps", "crop_size",
                                                "stop_mm", "object_batch")} | {"views": cfg.views_for(args.mode == "rgb"), "set": args.set},
        "iterations_per_object": result.iterations / n,
        "stages_s_per_object": {k: v / n for k, v in result.timings.items()},
        "phases_s_per_object": {k: v / n for k, v in timed.seconds.items()},
        "channels_last": args.channels_last, "ops": ops, "threads": args.threads, "loadavg": os.getloadavg()[0],
    }
    lines = [f"{result.objects} object(s), {out['iterations_per_object']:.1f} inner iterations each; seconds per object:",
             "", "| stage | s/object |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" for k, v in out["stages_s_per_object"].items()]
    lines += ["", "| network phase | s/object |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" for k, v in out["phases_s_per_object"].items()]
    lines += ["", "| operator (self CPU) | s/object | share | calls |", "|---|---|---|---|"]
    lines += [f"| {o['op']}{' ' + o['shapes'] if 'shapes' in o else ''} | {o['self_s_per_object']:.3f} | "
              f"{100 * o['share']:.1f}% | {o['calls']} |" for o in ops]
    table = "\n".join(lines)
    print(table)
    write_report(args.out, "profile_refine", out, "Where the learned refiner's time goes", table)


if __name__ == "__main__":
    main()
