"""Time of one training step, native vs torch backend, measured side by side.

    python benchmarks/bench_train.py [--repeats 5] [--threads 1] [--crops 224x160,128x96]

A step is what ``cir train`` does per iteration, end to end: draw a batch of 4
samples (images read, augmented, depth holes filled), crop and render around
the perturbed poses, unroll the inner loop (``small`` network, 1 view, 10 inner
iterations, 3 Gauss-Newton steps each), backward through the network and
BD-PnP, clip, AdamW. The backends differ in BD-PnP, the correlation lookup and
bilinear sampling; the convolutions are torch's in both. Each repeat runs both
backends on the same batch, alternating which goes first, after one warm-up
step each; the table gives medians and minima (the least disturbed run, as the
machine is shared) and the ratio torch / native of each.

Writes benchmarks/out/bench_train.json and .md.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time

import torch
from _report import markdown_table, write_report

import cir
from cir.data.synth import generate
from cir.train.step import TrainConfig
from cir.train.trainer import Trainer, TrainerConfig

BACKENDS = ("native", "torch")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: steady on a shared machine)")
    ap.add_argument("--crops", default="224x160,128x96", help="crop sizes WxH: the small preset's and the shipped model's")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--inner", type=int, default=10)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "out"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if "native" not in cir.ops.backends():
        raise SystemExit("bench_train: the native extension is not built")

    root = os.path.join(tempfile.gettempdir(), "cir_bench_train_ds")
    if not os.path.isdir(os.path.join(root, "train_pbr")):
        generate(root, scenes=1, images=8, num_procedural=6, split="train_pbr", seed=5, progress=False)
    rows = []
    with tempfile.TemporaryDirectory() as out:
        for crop in args.crops.split(","):
            w, h = (int(v) for v in crop.lower().split("x"))
            trainers = {
                b: Trainer(TrainerConfig(dataset=root, out=os.path.join(out, f"{crop}_{b}"), network="small",
                                         crop_width=w, crop_height=h, batch_size=args.batch_size, progress=False,
                                         tensorboard=False, warmup_steps=1,
                                         step=TrainConfig(num_views=1, inner_loops=args.inner, solver_steps=3,
                                                          backend=b)))
                for b in BACKENDS
            }
            times: dict[str, list[float]] = {b: [] for b in BACKENDS}
            for r in range(args.repeats + 1):
                order = BACKENDS if r % 2 == 0 else BACKENDS[::-1]
                for b in order:
                    tr = trainers[b]
                    torch.manual_seed(r)
                    start = time.perf_counter()
                    batch, points, syms = tr.batch_at(r)
                    tr.train_once(batch, points, syms, 1e-4)
                    if r > 0:  # r = 0 is the warm-up
                        times[b].append(time.perf_counter() - start)
            row = {"crop": [w, h], "batch_size": args.batch_size, "inner_loops": args.inner, "views": 1,
                   **{f"{b}_median_s": statistics.median(times[b]) for b in BACKENDS},
                   **{f"{b}_min_s": min(times[b]) for b in BACKENDS}, "times_s": times}
            row["speedup_median"] = row["torch_median_s"] / row["native_median_s"]
            row["speedup_min"] = row["torch_min_s"] / row["native_min_s"]
            rows.append(row)
            print(f"{w}x{h}: native {row['native_median_s']:.2f} s, torch {row['torch_median_s']:.2f} s per step "
                  f"(median; torch/native {row['speedup_median']:.2f}x, minima {row['speedup_min']:.2f}x)", flush=True)

    table = markdown_table(["crop", "native s/step (median, min)", "torch s/step (median, min)",
                            "torch / native (median, min)"],
                           [[f"{r['crop'][0]}x{r['crop'][1]}", f"{r['native_median_s']:.2f}, {r['native_min_s']:.2f}",
                             f"{r['torch_median_s']:.2f}, {r['torch_min_s']:.2f}",
                             f"**{r['speedup_median']:.2f}x**, {r['speedup_min']:.2f}x"] for r in rows])
    print(table)
    result = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch_threads": args.threads,
                          "torch": torch.__version__, "cir": cir.__version__, "loadavg": os.getloadavg()},
              "repeats": args.repeats, "rows": rows}
    write_report(args.out, "bench_train", result, "One training step (batch 4, small, 10 inner, 1 view), native vs torch", table)


if __name__ == "__main__":
    main()
