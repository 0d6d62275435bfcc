"""Batched MSSD / MSPD against a Python loop over the per-pose functions.

The issue's goal: 1000 poses x 315 symmetries (one continuous axis at the
default discretisation) x 1000 model points, batched at least 20x faster than
the loop. Both run side by side in this one process; the batched values are
checked against the loop's.

    PYTHONPATH=python python benchmarks/bench_eval.py [--poses 1000] [--points 1000] [--device cpu]

Prints a table and writes benchmarks/out/bench_eval.json.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from cir.eval.batched import mspd_batched, mssd_batched
from cir.eval.pose_error import mspd, mssd
from cir.geometry.symmetry import symmetries

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
CYLINDER = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}

# Estimate distributions: rotation noise (rad), translation noise (mm), fraction replaced by random poses.
DISTRIBUTIONS = {
    "refined": (0.03, 3.0, 0.0),     # what a refiner outputs: mostly close
    "mixed": (0.15, 15.0, 0.3),      # a detector's first guesses, 30 % wrong
    "random": (0.0, 0.0, 1.0),       # worst case for pruning: unrelated rotations
}


def make_poses(n: int, dist: str, seed: int = 0):
    rot_noise, t_noise, wrong = DISTRIBUTIONS[dist]
    rng = np.random.default_rng(seed)
    R_g = Rotation.random(n, random_state=seed).as_matrix()
    t_g = np.c_[rng.uniform(-150, 150, (n, 2)), rng.uniform(500, 1200, n)]
    R_e = Rotation.from_rotvec(rng.normal(size=(n, 3)) * rot_noise).as_matrix() @ R_g
    t_e = t_g + rng.normal(size=(n, 3)) * t_noise
    bad = rng.random(n) < wrong
    R_e[bad] = Rotation.random(int(bad.sum()), random_state=seed + 1).as_matrix()
    t_e[bad] = t_g[bad] + rng.normal(size=(int(bad.sum()), 3)) * 40
    return R_e, t_e, R_g, t_g


def model_points(n: int, seed: int = 0) -> np.ndarray:
    """Surface-like points of a 120 mm tall, 70 mm wide object (mm)."""
    rng = np.random.default_rng(seed)
    phi = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(-60, 60, n)
    r = 35 + 5 * np.sin(3 * phi) + 0.1 * z
    return np.c_[r * np.cos(phi), r * np.sin(phi), z]


def _sync(device):
    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=1000)
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--distributions", default=",".join(DISTRIBUTIONS))
    ap.add_argument("--threads", type=int, default=1,
                    help="torch CPU threads (default 1, like the single-threaded numpy loop)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out", "bench_eval.json"))
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    syms = symmetries(CYLINDER)
    pts = model_points(args.points)
    rows = []
    for dist in args.distributions.split(","):
        R_e, t_e, R_g, t_g = make_poses(args.poses, dist)
        for name, loop_fn, batch_fn in (
            ("mssd", lambda i: mssd(R_e[i], t_e[i][:, None], R_g[i], t_g[i][:, None], pts, syms),
             lambda: mssd_batched(R_e, t_e, R_g, t_g, pts, syms, device=args.device)),
            ("mspd", lambda i: mspd(R_e[i], t_e[i][:, None], R_g[i], t_g[i][:, None], K, pts, syms),
             lambda: mspd_batched(R_e, t_e, R_g, t_g, K, pts, syms, device=args.device)),
        ):
            t0 = time.perf_counter()
            loop = np.array([loop_fn(i) for i in range(args.poses)])
            t_loop = time.perf_counter() - t0
            batch_fn()  # warm-up (allocations, CUDA context)
            _sync(args.device)
            t0 = time.perf_counter()
            batched = batch_fn()
            _sync(args.device)
            t_batch = time.perf_counter() - t0
            batched = batched.cpu().numpy()
            rows.append({
                "distribution": dist, "metric": name, "poses": args.poses, "symmetries": len(syms),
                "points": args.points, "loop_s": t_loop, "batched_s": t_batch, "speedup": t_loop / t_batch,
                "max_abs_diff": float(np.abs(loop - batched).max()),
                "max_rel_diff": float((np.abs(loop - batched) / np.maximum(loop, 1e-12)).max()),
            })
            r = rows[-1]
            print(f"{dist:>8} {name:>5}  loop {r['loop_s']:7.2f} s  batched {r['batched_s']:7.3f} s  "
                  f"speed-up {r['speedup']:6.1f}x  max |diff| {r['max_abs_diff']:.2e}", flush=True)

    print()
    print(f"{'distribution':>12} {'metric':>6} {'loop s':>8} {'batched s':>10} {'speed-up':>9} {'max rel diff':>13}")
    for r in rows:
        print(f"{r['distribution']:>12} {r['metric']:>6} {r['loop_s']:8.2f} {r['batched_s']:10.3f} "
              f"{r['speedup']:8.1f}x {r['max_rel_diff']:13.1e}")
    meta = {"device": args.device, "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
            "cpu": platform.processor() or platform.machine(), "cpus": os.cpu_count()}
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"meta": meta, "rows": rows}, f, indent=2)
    print(f"\nwritten to {args.out}  ({meta})")


if __name__ == "__main__":
    main()
