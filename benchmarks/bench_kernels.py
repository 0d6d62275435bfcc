"""Native kernels against their torch twins, side by side in one run.

    python benchmarks/bench_kernels.py [--repeats 5] [--out benchmarks/out/kernels.json]

Shapes are the refiner's: correlation B=14 image-render pairs, C=128 features
on a 60x80 grid, 4 levels, radius 3; BD-PnP B=1 object, N=7 renders, 60x80,
10 Gauss-Newton steps. ``corr_all_pairs_build`` builds the pyramid (volume and pooled
levels) at the shipped model's shapes instead: 14 pairs, C=64, 36x48. Every figure is the median of ``--repeats`` timed runs
after a warm-up. Beside each native time: the lower bound this machine allows,
max(bytes / measured memory bandwidth, flops / measured matmul rate), and the
native time as a multiple of it.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Callable

import torch

import cir
from cir.ops import CorrPyramid, bdpnp, bilinear_sample

try:
    from cir.testing import bdpnp_problem
except ImportError:  # installs before cir.testing (bench_kernels_ab.py runs this file against old installs)
    from cir.ops.problems import bdpnp_problem

TARGETS = {  # native speed-up over torch required by the issues
    "corr_all_pairs_fwd": 4.0,  # the lookup inference uses
    "corr_all_pairs_fwd_bwd": 4.0,
    "bilinear_fwd_bwd": 2.0,
    "bilinear_fwd_bwd_coords": 2.0,
    "bdpnp_fwd": 10.0,
    "bdpnp_fwd_bwd": 8.0,
}


def median_time(fn: Callable[[], object], repeats: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2]


def machine_limits(repeats: int) -> dict:
    n = 64 * 2**20  # 256 MB of float32
    src, dst = torch.rand(n), torch.empty(n)
    t = median_time(lambda: dst.copy_(src), repeats)
    bandwidth = 2 * 4 * n / t  # read + write
    m = 2048
    a, b = torch.rand(m, m), torch.rand(m, m)
    t = median_time(lambda: a @ b, repeats)
    return {"memory_bandwidth_GBps": bandwidth / 1e9, "matmul_GFLOPs_f32": 2 * m**3 / t / 1e9}


def bound(bytes_moved: float, flops: float, limits: dict) -> float:
    return max(bytes_moved / (limits["memory_bandwidth_GBps"] * 1e9), flops / (limits["matmul_GFLOPs_f32"] * 1e9))


def feature_maps(shape, seed: int):
    """Two random feature maps needing gradients and in-range lookup coordinates."""
    B, C, H, W = shape
    g = torch.Generator().manual_seed(seed)
    f1 = torch.randn(B, C, H, W, generator=g).requires_grad_(True)
    f2 = torch.randn(B, C, H, W, generator=g).requires_grad_(True)
    coords = torch.rand(B, H, W, 2, generator=g) * torch.tensor([W - 1.0, H - 1.0])
    return f1, f2, coords


def bench_corr_build(repeats: int, limits: dict, shape=(14, 64, 36, 48), levels=4) -> dict:
    """Building the all-pairs pyramid (volume and pooled levels) at the shipped model's shapes
    (``small``, 192 x 144 crops, 7 views): the native side's buffers are on huge pages."""
    B, C, H, W = shape
    f1, f2, _ = feature_maps(shape, seed=1)
    f1, f2 = f1.detach(), f2.detach()
    times = {}
    for backend in ("native", "torch"):
        def build():
            with torch.no_grad():
                return CorrPyramid(f1, f2, num_levels=levels, radius=1, backend=backend).volume_levels
        times[backend] = median_time(build, repeats)
    P = H * W
    volume_bytes = B * P * P * 4 * sum(4.0**-l for l in range(levels))
    return _row("corr_all_pairs_build", times["native"], times["torch"],
                bound(volume_bytes, 2.0 * B * P * P * C, limits))


def bench_corr(repeats: int, limits: dict, shape=(14, 128, 60, 80), levels=4, radius=3) -> list[dict]:
    B, C, H, W = shape
    f1, f2, coords = feature_maps(shape, seed=0)
    K = 2 * radius + 1
    P = H * W
    rows = []
    times = {}
    for backend in ("native", "torch"):
        pyr = CorrPyramid(f1, f2, num_levels=levels, radius=radius, backend=backend)  # volume built once

        def fwd():
            with torch.no_grad():
                return pyr(coords)

        def fwd_bwd():
            out = pyr(coords)
            out.backward(torch.ones_like(out), retain_graph=True)

        times[backend] = (median_time(fwd, repeats), median_time(fwd_bwd, max(3, repeats // 2)))
        f1.grad = f2.grad = None
    # ideal traffic: per pixel and level, (K+1) cache lines of the volume patch and K*K outputs
    fwd_bytes = B * P * levels * ((K + 1) * 64 + K * K * 4)
    # backward: per window cell one C-vector of pooled f2 read and updated, plus f1 and its gradient
    bwd_flops = B * P * levels * (K + 1) ** 2 * C * 4
    bwd_bytes = B * P * (levels * K * K * 4 + 2 * C * 4) + 3 * sum(B * C * (H >> l) * (W >> l) * 4 for l in range(levels))
    for name, i, nbytes, flops in (("corr_all_pairs_fwd", 0, fwd_bytes, 0.0),
                                   ("corr_all_pairs_fwd_bwd", 1, fwd_bytes + bwd_bytes, bwd_flops)):
        rows.append(_row(name, times["native"][i], times["torch"][i], bound(nbytes, flops, limits)))
    return rows


def bench_on_the_fly(repeats: int, limits: dict, shape=(14, 128, 60, 80), levels=4, radius=3) -> list[dict]:
    B, C, H, W = shape
    f1, f2, coords = feature_maps(shape, seed=1)
    K = 2 * radius + 1
    times = {}
    for backend in ("native", "torch"):
        reps = repeats if backend == "native" else 1  # the torch twin loops over 196 offsets: slow by design

        def fwd_bwd():
            pyr = CorrPyramid(f1, f2, num_levels=levels, radius=radius, mode="on_the_fly", backend=backend)
            out = pyr(coords)
            out.backward(torch.ones_like(out))

        def fwd():
            with torch.no_grad():
                return CorrPyramid(f1, f2, num_levels=levels, radius=radius, mode="on_the_fly", backend=backend)(coords)

        times[backend] = (median_time(fwd, reps, warmup=1 if backend == "native" else 0),
                          median_time(fwd_bwd, reps, warmup=1 if backend == "native" else 0))
    flops = B * H * W * levels * (K + 1) ** 2 * C * 2
    return [
        _row("corr_on_the_fly_fwd", times["native"][0], times["torch"][0], bound(0, flops, limits)),
        _row("corr_on_the_fly_fwd_bwd", times["native"][1], times["torch"][1], bound(0, 3 * flops, limits)),
    ]


_MEMORY_PROBE = textwrap.dedent(
    """
    import os, sys, torch
    import cir
    mode, backward, B, C, H, W = sys.argv[1], sys.argv[2] == "1", *map(int, sys.argv[3:7])
    torch.manual_seed(0)
    f1 = torch.randn(B, C, H, W, requires_grad=True)
    f2 = torch.randn(B, C, H, W, requires_grad=True)
    coords = torch.rand(B, H, W, 2) * torch.tensor([W - 1.0, H - 1.0])
    def status(key):  # kB fields of /proc/self/status; VmHWM is this process's peak RSS
        with open("/proc/self/status") as f:
            return next(int(l.split()[1]) * 1024 for l in f if l.startswith(key + ":"))
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # reset the peak to the current RSS
    before = status("VmRSS")
    pyr = cir.ops.CorrPyramid(f1, f2, mode=mode)
    out = pyr(coords)
    if backward:
        out.backward(torch.ones_like(out))
    print(status("VmHWM") - before)
    """
)


def bench_memory(shape=(14, 128, 60, 80)) -> dict:
    """Peak resident memory added by building a pyramid and looking it up once (fresh process per figure).

    "forward": build + one lookup; "forward_backward": the same plus the backward pass, which also
    holds the output gradient and the feature-map gradients that both modes need.
    """
    res = {}
    for phase, flag in (("forward", "0"), ("forward_backward", "1")):
        for mode in ("all_pairs", "on_the_fly"):
            out = subprocess.run([sys.executable, "-c", _MEMORY_PROBE, mode, flag, *map(str, shape)],
                                 capture_output=True, text=True, check=True)
            res[f"{phase}_{mode}"] = int(out.stdout.strip().splitlines()[-1])
        res[f"{phase}_ratio"] = res[f"{phase}_on_the_fly"] / res[f"{phase}_all_pairs"]
    return res


def bench_bilinear(repeats: int, limits: dict, shape=(14, 1, 60, 80)) -> list[dict]:
    B, C, H, W = shape
    g = torch.Generator().manual_seed(2)
    image = torch.rand(B, C, H, W, generator=g).requires_grad_(True)
    coords = (torch.rand(B, H, W, 2, generator=g) * torch.tensor([W + 2.0, H + 2.0]) - 1).requires_grad_(True)
    grad_out = torch.randn(B, C, H, W, generator=g)  # a dense upstream gradient, as inside a network
    times = {}
    for backend in ("native", "torch"):
        def fwd():
            with torch.no_grad():
                return bilinear_sample(image, coords, backend=backend)

        def fwd_bwd():
            torch.autograd.grad(bilinear_sample(image, coords, backend=backend), (image, coords), grad_out)

        def fwd_bwd_coords():  # the refiner's use: depth maps need no gradient, coordinates do
            torch.autograd.grad(bilinear_sample(image.detach(), coords, backend=backend), (coords,), grad_out)

        times[backend] = (median_time(fwd, repeats * 20, warmup=5), median_time(fwd_bwd, repeats * 20, warmup=5),
                          median_time(fwd_bwd_coords, repeats * 20, warmup=5))
    n = B * H * W
    fwd_bytes = n * (8 + 4 * C) + B * C * H * W * 4
    bwd_bytes = fwd_bytes + n * (8 + 4 * C) + 2 * B * C * H * W * 4
    return [
        _row("bilinear_fwd", times["native"][0], times["torch"][0], bound(fwd_bytes, 0, limits)),
        _row("bilinear_fwd_bwd", times["native"][1], times["torch"][1], bound(fwd_bytes + bwd_bytes, 0, limits)),
        _row("bilinear_fwd_bwd_coords", times["native"][2], times["torch"][2], bound(2 * fwd_bytes, 0, limits)),
    ]


def bench_bdpnp(repeats: int, limits: dict, B=1, N=7, H=60, W=80, iters=10) -> list[dict]:
    p = bdpnp_problem(B=B, N=N, H=H, W=W, dtype=torch.float32, noise=0.5, seed=3)
    times = {}
    for backend in ("native", "torch"):
        args = [t.clone() for t in p.args()]
        for i in (0, 4, 5, 7, 8):
            args[i].requires_grad_(True)

        def fwd():
            with torch.no_grad():
                return bdpnp(*args, iters=iters, backend=backend)

        def fwd_bwd():
            bdpnp(*args, iters=iters, backend=backend).sum().backward()

        times[backend] = (median_time(fwd, repeats * 4, warmup=2), median_time(fwd_bwd, repeats * 4, warmup=2))
    pixels = B * N * H * W * 2  # both directions
    # per pixel and step: projection and Jacobian (~60 flops), 3 components x (21 + 6) multiply-adds
    fwd_flops = iters * pixels * (60 + 3 * 27 * 2)
    fwd_bytes = iters * pixels * (4 + 3 * 4 * 2)  # inverse depth, targets and weights re-read each step
    return [
        _row("bdpnp_fwd", times["native"][0], times["torch"][0], bound(fwd_bytes, fwd_flops, limits)),
        _row("bdpnp_fwd_bwd", times["native"][1], times["torch"][1], bound(3 * fwd_bytes, 4 * fwd_flops, limits)),
    ]


def _row(name: str, native: float, torch_: float, lower_bound: float) -> dict:
    return {
        "name": name,
        "native_ms": native * 1e3,
        "torch_ms": torch_ * 1e3,
        "speedup": torch_ / native,
        "target": TARGETS.get(name),
        "machine_bound_ms": lower_bound * 1e3,
        "native_over_bound": native / lower_bound if lower_bound > 0 else None,
    }


def print_table(rows: list[dict], memory: dict | None, limits: dict) -> None:
    print(f"machine: {limits['memory_bandwidth_GBps']:.1f} GB/s copy bandwidth, "
          f"{limits['matmul_GFLOPs_f32']:.1f} GFLOP/s float32 matmul, {torch.get_num_threads()} threads")
    head = f"{'kernel':26s} {'native ms':>10s} {'torch ms':>10s} {'speed-up':>9s} {'target':>7s} {'bound ms':>9s} {'x bound':>8s}"
    print(head)
    print("-" * len(head))
    for r in rows:
        target = f"{r['target']:.0f}x" if r["target"] else "-"
        verdict = "" if not r["target"] else ("  ok" if r["speedup"] >= r["target"] else "  MISSED")
        xb = f"{r['native_over_bound']:.1f}" if r["native_over_bound"] else "-"
        print(f"{r['name']:26s} {r['native_ms']:10.2f} {r['torch_ms']:10.2f} {r['speedup']:8.1f}x {target:>7s} "
              f"{r['machine_bound_ms']:9.2f} {xb:>8s}{verdict}")
    if memory is None:
        return
    print("\npeak memory added (B=14, C=128, 60x80, 4 levels, r=3):")
    for phase in ("forward", "forward_backward"):
        target = " (target < 0.1)" if phase == "forward" else ""
        print(f"  {phase:17s} all_pairs {memory[phase + '_all_pairs'] / 2**20:7.0f} MiB   on_the_fly "
              f"{memory[phase + '_on_the_fly'] / 2**20:6.0f} MiB   ratio {memory[phase + '_ratio']:.3f}{target}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default="benchmarks/out/kernels.json")
    parser.add_argument("--skip-on-the-fly-torch", action="store_true", help="skip the slow torch on-the-fly twin")
    parser.add_argument("--skip-memory", action="store_true", help="skip the peak-memory probes")
    parser.add_argument("--only", default=None,
                        help="comma-separated subset of corr, on_the_fly, bilinear, bdpnp (default: all)")
    args = parser.parse_args(argv)
    if not cir.ops.backends()["native"]:
        print("the native extension is not built: nothing to compare", file=sys.stderr)
        return 1
    groups = ("corr", "on_the_fly", "bilinear", "bdpnp")
    only = set(groups if args.only is None else filter(None, args.only.split(",")))
    if only - set(groups):
        parser.error(f"--only: unknown {sorted(only - set(groups))}; choose from {', '.join(groups)}")
    if args.skip_on_the_fly_torch:
        only.discard("on_the_fly")
    limits = machine_limits(args.repeats)
    rows = bench_corr(args.repeats, limits) + [bench_corr_build(args.repeats, limits)] if "corr" in only else []
    if "on_the_fly" in only:
        rows += bench_on_the_fly(max(1, args.repeats // 2), limits)
    if "bilinear" in only:
        rows += bench_bilinear(args.repeats, limits)
    if "bdpnp" in only:
        rows += bench_bdpnp(args.repeats, limits)
    memory = None if args.skip_memory else bench_memory()
    print_table(rows, memory, limits)
    command = ("python benchmarks/bench_kernels.py" + (f" --repeats {args.repeats}" if args.repeats != 5 else "")
               + (" --skip-on-the-fly-torch" if args.skip_on_the_fly_torch else "")
               + (" --skip-memory" if args.skip_memory else "") + (f" --only {args.only}" if args.only else ""))
    result = {
        "command": command,
        "dataset": {},
        "machine": {**limits, "threads": torch.get_num_threads(), "cpu_count": os.cpu_count(),
                    "platform": platform.platform(), "torch": torch.__version__, "cir": cir.__version__},
        "rows": rows,
        "peak_memory_bytes": memory,
        "all_targets_met": all(r["speedup"] >= r["target"] for r in rows if r["target"])
        and (memory is None or memory["forward_ratio"] < 0.1),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
