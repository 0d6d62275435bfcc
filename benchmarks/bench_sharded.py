"""One process against K: `cir refine` on one machine, alone and under torchrun.

    python benchmarks/bench_sharded.py [--data D] [--seed 11] [--methods dis,small-synth] [--mode rgbd]
                                       [--procs 2] [--threads 1] [--max-images N]

Per method, on the same images and initial poses (the paper's noise on the ground truth):
the wall time of ``python -m cir refine ... --threads T`` (one process) and of ``torchrun
--standalone --nproc_per_node=K -m cir refine ... --threads T``, start-up included (each rank
loads the model and builds its renderer). The K-rank CSV must hold the rows of the one-process
CSV (poses to 1e-9, scores alike, up to row order and the time column); the script fails if it
does not. ``--max-images`` keeps the first N images of the set (the learned model takes about
half a minute per object on one core here). The two runs go one after the other, so both see
the same machine; on a 2-core machine two ranks of one thread each can at best halve the time.

Prints a table and writes benchmarks/out/bench_sharded.json and .md.
"""
from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch
from _dataset import add_dataset_arguments, open_test_set
from _report import write_report

import cir
from cir.data.results import read_results, write_results
from cir.data.perturb import perturbed_ground_truth


def _key(e):
    return (e.scene_id, e.im_id, e.obj_id)


def same_rows(a: list, b: list) -> str | None:
    """None when the two result lists hold the same rows up to order and time, else what differs."""
    a, b = sorted(a, key=_key), sorted(b, key=_key)
    if [_key(e) for e in a] != [_key(e) for e in b]:
        return f"different rows: {len(a)} against {len(b)}"
    for x, y in zip(a, b):
        if not np.allclose(x.pose, y.pose, atol=1e-9) or abs(x.score - y.score) > 1e-9:
            return f"scene {x.scene_id} image {x.im_id} object {x.obj_id}: poses or scores differ"
    return None


def _run(cmd: list[str], threads: int, cwd: str) -> float:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT", "TORCHELASTIC_RUN_ID"):
        env.pop(name, None)
    start = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=cwd)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"bench_sharded: {' '.join(cmd)} exited with {proc.returncode}:\n{proc.stderr[-3000:]}")
    return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_dataset_arguments(ap, seed=11, seed_help="synthetic data seed (when --data does not exist)")
    ap.add_argument("--max-images", type=int, default=None, help="refine only the first N images")
    ap.add_argument("--methods", default="dis", help="comma-separated: dis or a shipped model name / checkpoint")
    ap.add_argument("--mode", default="rgbd", choices=("rgbd", "rgb"))
    ap.add_argument("--procs", type=int, default=2, help="torchrun ranks (K)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per process")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "out"))
    args = ap.parse_args()
    if args.procs < 2 or args.threads < 1 or (args.max_images is not None and args.max_images < 1):
        raise SystemExit("bench_sharded: --procs must be >= 2, --threads and --max-images >= 1")

    ds, dataset = open_test_set(args)
    root = dataset["root"]
    init = perturbed_ground_truth(ds, seed=0)
    images = sorted({(e.scene_id, e.im_id) for e in init})[: args.max_images]
    init = [e for e in init if (e.scene_id, e.im_id) in set(images)]
    rows = []
    with tempfile.TemporaryDirectory() as work:
        init_csv = os.path.join(work, "init.csv")
        write_results(init_csv, init)
        for method in args.methods.split(","):
            model = ["--flow", "dis"] if method == "dis" else ["--weights", method]
            common = ["refine", "--dataset", root, "--init", init_csv, "--mode", args.mode, "--quiet",
                      "--threads", str(args.threads), *model]
            one, many = os.path.join(work, f"{method}_one.csv"), os.path.join(work, f"{method}_many.csv")
            t1 = _run([sys.executable, "-m", "cir", *common, "--out", one], args.threads, work)
            tk = _run([sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={args.procs}",
                       "-m", "cir", *common, "--out", many], args.threads, work)
            problem = same_rows(read_results(one), read_results(many))
            if problem:
                raise SystemExit(f"bench_sharded: {method}: the {args.procs}-rank CSV differs from one process's: {problem}")
            row = {"method": os.path.basename(method), "mode": args.mode, "images": len(images), "objects": len(init),
                   "threads_per_process": args.threads, "procs": args.procs, "wall_s_one": t1, "wall_s_many": tk,
                   "speedup": t1 / tk, "same_rows": True}
            rows.append(row)
            print(f"{row['method']:12s} {len(images)} images {len(init)} objects: 1 process {t1:.1f} s, "
                  f"{args.procs} processes {tk:.1f} s ({row['speedup']:.2f}x), same rows", flush=True)
    table = "\n".join(
        ["| method | mode | images | objects | threads / process | 1 process s | K processes s | K | speed-up | same rows |",
         "|---|---|---|---|---|---|---|---|---|---|"]
        + [f"| {r['method']} | {r['mode']} | {r['images']} | {r['objects']} | {r['threads_per_process']} | "
           f"{r['wall_s_one']:.1f} | {r['wall_s_many']:.1f} | {r['procs']} | {r['speedup']:.2f}x | yes |" for r in rows])
    print(table)
    result = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch": torch.__version__,
                          "cir": cir.__version__},
              "dataset": {**dataset, "images": len(images)}, "rows": rows}
    write_report(args.out, "bench_sharded", result, "One process against K under torchrun (cir refine)", table)


if __name__ == "__main__":
    main()
