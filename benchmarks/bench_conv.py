"""The network's convolutions at inference: oneDNN (channels-last, channels-first) against NNPACK's Winograd.

    python benchmarks/bench_conv.py [--config small] [--crop 144x192] [--renders 7] [--repeats 5]
                                    [--threads 1] [--out benchmarks/out]   (bench_conv.json / .md)

One object with N renders (2N pairs) through one ``begin`` and one ``revise`` of
:class:`~cir.model.NetworkEstimator` records every convolution the network runs,
with its shapes and phase. Each distinct convolution is then timed alone, in rounds
that alternate the three ways (the minimum over ``--repeats`` rounds, in ms):

* ``oneDNN CL``: torch's default CPU convolution on channels-last input and weight;
* ``oneDNN CF``: the same on channels-first tensors;
* ``NNPACK``: ``cir.model.conv.conv2d`` inside ``winograd()``, where the layer is eligible.

The last rows time the estimator itself, ``winograd=False`` (the earlier default:
channels-last oneDNN) against ``winograd=None`` (the default), in alternating rounds:
``begin`` and one ``revise``.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.nn.modules.utils import _pair

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import write_report  # noqa: E402
from bench_model import inputs  # noqa: E402

from cir.model import CIRNetwork, NetworkConfig, NetworkEstimator  # noqa: E402
from cir.model import conv as conv_mod  # noqa: E402


def record(est: NetworkEstimator, case) -> Counter:
    """(phase, input shape, weight shape, stride, padding) -> calls, over one begin and one revise."""
    seen: Counter = Counter()
    real = F.conv2d
    phase = ["begin"]

    def spy(x, w, b=None, stride=1, padding=0, dilation=1, groups=1):
        seen[phase[0], tuple(x.shape), tuple(w.shape), _pair(stride), _pair(padding), b is not None] += 1
        return real(x, w, b, stride, padding, dilation, groups)

    pairs, G, r2i, i2r = case
    F.conv2d = spy
    try:
        with torch.no_grad():
            state = est.begin(pairs)
            phase[0] = "revise"
            est.revise(state, G, r2i, i2r)
    finally:
        F.conv2d = real
    return seen


def _time(fn, repeats: int) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def time_layers(layers: Counter, repeats: int) -> list[dict]:
    rows = []
    for (phase, xs, ws, stride, padding, has_bias), calls in layers.items():
        g = torch.Generator().manual_seed(0)
        x, w = torch.randn(xs, generator=g), torch.randn(ws, generator=g) / ws[1] ** 0.5
        b = torch.randn(ws[0], generator=g) if has_bias else None
        xl, wl = x.contiguous(memory_format=torch.channels_last), w.contiguous(memory_format=torch.channels_last)
        with torch.no_grad(), conv_mod.winograd() as on:
            eligible = on and conv_mod._eligible(x, w, stride, padding, 1, 1)
            ways = {
                "onednn_cl": lambda: F.conv2d(xl, wl, b, stride, padding),
                "onednn_cf": lambda: F.conv2d(x, w, b, stride, padding),
            }
            if eligible:
                ways["nnpack"] = lambda: conv_mod.conv2d(x, w, b, stride, padding)
            best = {k: float("inf") for k in ways}
            for _ in range(repeats):  # alternate the ways within each round: they see the same load
                for k, fn in ways.items():
                    best[k] = min(best[k], _time(fn, 1))
        macs = xs[0] * ws[0] * ws[1] * ws[2] * ws[3] * (xs[2] // stride[0]) * (xs[3] // stride[1])
        rows.append({"phase": phase, "calls": calls, "input": list(xs), "weight": list(ws), "stride": list(stride),
                     "gmacs": macs / 1e9, **{f"{k}_ms": 1e3 * v for k, v in best.items()}})
    return rows


def time_estimator(network: CIRNetwork, case, repeats: int) -> dict:
    ests = {"direct": NetworkEstimator(network, winograd=False), "winograd": NetworkEstimator(network)}
    pairs, G, r2i, i2r = case
    out = {k: {"begin": float("inf"), "revise": float("inf")} for k in ests}
    with torch.no_grad():
        for _ in range(repeats + 1):  # the first round warms up both
            for k, est in ests.items():
                t = time.perf_counter()
                state = est.begin(pairs)
                t1 = time.perf_counter()
                est.revise(state, G, r2i, i2r)
                t2 = time.perf_counter()
                out[k]["begin"] = min(out[k]["begin"], t1 - t)
                out[k]["revise"] = min(out[k]["revise"], t2 - t1)
    return out


def table(rows: list[dict], est: dict) -> str:
    lines = ["| phase | calls | input (P, C, H, W) | kernel (K, C, kh, kw) | stride | GMAC | oneDNN CL ms | oneDNN CF ms "
             "| NNPACK ms | NNPACK / CL |", "|---|---|---|---|---|---|---|---|---|---|"]
    totals: dict = {}
    for r in rows:
        nn_ms = r.get("nnpack_ms")
        best_default = r["onednn_cl_ms"]
        lines.append(
            f"| {r['phase']} | {r['calls']} | {tuple(r['input'])} | {tuple(r['weight'])} | {r['stride'][0]} | "
            f"{r['gmacs']:.3f} | {r['onednn_cl_ms']:.1f} | {r['onednn_cf_ms']:.1f} | "
            f"{'-' if nn_ms is None else f'{nn_ms:.1f}'} | {'-' if nn_ms is None else f'{nn_ms / best_default:.2f}'} |")
        t = totals.setdefault(r["phase"], [0.0, 0.0])
        t[0] += r["calls"] * r["onednn_cl_ms"]
        t[1] += r["calls"] * (nn_ms if nn_ms is not None else r["onednn_cl_ms"])
    lines.append("")
    lines.append("| phase | convolutions, oneDNN CL ms | convolutions, NNPACK where eligible ms | ratio "
                 "| estimator, winograd=False ms | estimator, default ms | ratio |")
    lines.append("|---|---|---|---|---|---|---|")
    for phase, (cl, fast) in totals.items():
        d, w = 1e3 * est["direct"][phase], 1e3 * est["winograd"][phase]
        lines.append(f"| {phase} | {cl:.0f} | {fast:.0f} | {fast / cl:.2f} | {d:.0f} | {w:.0f} | {w / d:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default="small", choices=["small", "paper"])
    p.add_argument("--crop", default="144x192", help="crop HxW (the shipped model runs at 144x192)")
    p.add_argument("--renders", type=int, default=7)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "out"))
    a = p.parse_args(argv)
    if a.threads < 1 or a.repeats < 1 or a.renders < 1:
        p.error("--threads, --repeats and --renders must be >= 1")
    try:
        h, w = (int(v) for v in a.crop.split("x"))
    except ValueError:
        p.error(f"--crop: {a.crop!r} is not HxW")
    torch.set_num_threads(a.threads)
    cfg = replace(getattr(NetworkConfig, a.config)(), crop_height=h, crop_width=w)
    torch.manual_seed(0)
    network = CIRNetwork(cfg).eval()
    case = inputs(cfg, a.renders)
    layers = record(NetworkEstimator(network, winograd=False, channels_last=False), case)
    rows = time_layers(layers, a.repeats)
    est = time_estimator(network, case, a.repeats)
    text = table(rows, est)
    print(text)
    result = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch": torch.__version__,
                          "threads": a.threads, "nnpack": conv_mod.winograd_available()},
              "args": vars(a), "layers": rows, "estimator_s": est}
    write_report(a.out, "bench_conv", result, f"Convolutions of '{a.config}' at {a.crop}, {a.renders} renders", text)


if __name__ == "__main__":
    main()
