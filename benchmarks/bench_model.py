"""Forward time of the CIR network as a correspondence estimator, native vs torch backend.

    python benchmarks/bench_model.py [--inner 8] [--repeats 3] [--renders 7] [--threads T]
                                     [--candidates] [--train]
                                     [--out benchmarks/out/bench_model.json]   (+ .txt table)

One object (B=1) with N renders (7: the pose and +-22.5 deg about x, y, z), on
synthetic inputs at each config's crop size. Per config and backend:

* ``begin``: features of crop + renders, the correlation pyramid of all 2N
  pairs (both directions), context encoder;
* ``revise``: one inner iteration (lookup, depth residual, GRU, heads, masks);
* ``outer``: one outer loop, begin + ``--inner`` revises, timed end to end;
* ``refine (4x40)``: the paper's test schedule, 4 x (begin + 40 revises),
  extrapolated from the medians (and from the minima) above, not timed;
* ``cpu s``: median process CPU time of one revise (all threads), steadier than
  wall time when other jobs share the cores;
* ``corr MB``: the float32 all-pairs volume with its pooled levels.

Times are medians (and minima: the machine is shared, the least disturbed
run is the better estimate of the cost) of ``--repeats`` rounds after a warm-up,
each round running every config and backend once, so all see the same load, under ``torch.no_grad``
in eval mode, float32, with torch's thread count (2 here) or ``--threads``.
With 2 threads and another job on one of the 2 cores, every parallel region
waits for a descheduled thread and a revise can take 8x longer than alone;
``--threads 1`` gives steady per-core figures on a shared machine. The native and
torch backends differ only in the correlation lookup and bilinear sampling;
the convolutions are torch's in both. ``--candidates`` also times the
alternatives that were weighed for the ``small`` preset; ``--train`` one
training step (forward and backward through BD-PnP) per preset and backend.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

from cir.model import CIRNetwork, NetworkConfig, NetworkEstimator
from cir.ops import backends
from cir.correspondence import PairBatch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from _model_scene import induced  # noqa: E402  (the loop's induced correspondences, as in the tests)


def inputs(cfg: NetworkConfig, renders: int, seed: int = 0):
    """A PairBatch, pose and induced correspondences: a textured plane at 1 m filling half the crop."""
    from cir.geometry import se3_exp

    g = torch.Generator().manual_seed(seed)
    Hc, Wc = cfg.crop_height, cfg.crop_width
    H, W = cfg.grid_size
    K = torch.tensor([[0.8 * W, 0, (W - 1) / 2], [0, 0.8 * W, (H - 1) / 2], [0, 0, 1.0]])[None]
    G = torch.eye(4)[None].clone()
    G[:, 2, 3] = 1.0
    xi = torch.zeros(1, renders, 6)
    xi[..., 3:] = 0.2 * torch.randn(1, renders, 3, generator=g)
    Gr = G[:, None] @ se3_exp(xi)
    mask = torch.zeros(1, H, W, dtype=torch.bool)
    mask[:, H // 4: 3 * H // 4, W // 4: 3 * W // 4] = True
    invd = mask.float()
    pairs = PairBatch(
        crop_rgb=torch.rand(1, 3, Hc, Wc, generator=g), crop_invd=invd, crop_mask=mask,
        render_rgb=torch.rand(1, renders, 3, Hc, Wc, generator=g),
        render_invd=invd[:, None].repeat(1, renders, 1, 1), render_mask=mask[:, None].repeat(1, renders, 1, 1),
        K=K, Gr=Gr, rgb_only=cfg.rgb_only,
    )
    r2i, i2r = induced(G, Gr, K, pairs.render_invd, pairs.crop_invd)
    return pairs, G, r2i, i2r


def corr_volume_bytes(cfg: NetworkConfig, renders: int) -> float:
    """float32 all-pairs volume and pooled levels of one object's 2N pairs."""
    H, W = cfg.grid_size
    return 2 * renders * (H * W) ** 2 * sum(4.0**-l for l in range(cfg.corr_levels)) * 4


def median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2]


def _time_outer(est, pairs, G, r2i, i2r, inner):
    t0 = time.perf_counter()
    state = est.begin(pairs)
    t1 = time.perf_counter()
    steps, cpu = [], []
    for _ in range(inner):
        s, c = time.perf_counter(), time.process_time()
        est.revise(state, G, r2i, i2r)
        steps.append(time.perf_counter() - s)
        cpu.append(time.process_time() - c)
    return t1 - t0, steps, time.perf_counter() - t0, state.extras["corr_mode"], cpu


def bench(configs: dict[str, NetworkConfig], backends_: list[str], inner: int, repeats: int, renders: int) -> list[dict]:
    """Every (config, backend) once per round, ``repeats`` rounds: on a shared machine all of them
    see the same spread of load, and the minima compare fairly."""
    cases = {}
    for name, cfg in configs.items():
        torch.manual_seed(0)
        network = CIRNetwork(cfg).eval()
        for b in backends_:
            cases[name, b] = (cfg, network, NetworkEstimator(network, backend=b), inputs(cfg, renders))
    runs = {key: [] for key in cases}
    with torch.no_grad():
        for _, _, est, (pairs, G, r2i, i2r) in cases.values():  # warm-up
            _time_outer(est, pairs, G, r2i, i2r, 1)
        for _ in range(repeats):
            for key, (_, _, est, (pairs, G, r2i, i2r)) in cases.items():
                runs[key].append(_time_outer(est, pairs, G, r2i, i2r, inner))
    rows = []
    for (name, b), (cfg, network, _, _) in cases.items():
        rs = runs[name, b]
        begins = [r[0] for r in rs]
        steps = [s for r in rs for s in r[1]]
        outers = [r[2] for r in rs]
        bm, rm = median(begins), median(steps)
        rows.append({
            "config": name, "backend": b, "corr_mode": rs[0][3],
            "crop": [cfg.crop_height, cfg.crop_width], "grid": list(cfg.grid_size), "renders": renders,
            "parameters": network.num_parameters(), "inner": inner, "repeats": repeats,
            "corr_volume_MB": corr_volume_bytes(cfg, renders) / 1e6,
            "begin_s": bm, "begin_min_s": min(begins), "revise_s": rm, "revise_min_s": min(steps),
            "revise_cpu_s": median([c for r in rs for c in r[4]]),
            "outer_s": median(outers), "outer_min_s": min(outers),
            "refine_4x40_s_extrapolated": 4 * (bm + 40 * rm),
            "refine_4x40_min_s_extrapolated": 4 * (min(begins) + 40 * min(steps)),
        })
    return rows


def bench_train_step(name: str, cfg: NetworkConfig, backend: str, inner: int, renders: int) -> dict:
    """One training step as the authors train (begin + ``inner`` revises, 3 BD-PnP steps after each,
    a pose loss summed over steps), forward and backward: the faster of two runs."""
    from cir.ops import bdpnp

    torch.manual_seed(0)
    network = CIRNetwork(cfg).train()
    est = NetworkEstimator(network, backend=backend)
    pairs, G, r2i, i2r = inputs(cfg, renders)
    goal = G.clone()
    goal[:, 0, 3] += 0.01

    def step() -> tuple[float, float]:
        network.zero_grad(set_to_none=True)
        t0 = time.perf_counter()
        state, loss = est.begin(pairs), 0.0
        for _ in range(inner):
            rev = est.revise(state, G, r2i, i2r)
            Gn = bdpnp(G, pairs.Gr, pairs.K, pairs.render_invd, rev.tgt_r2i, rev.w_r2i, pairs.crop_invd,
                       rev.tgt_i2r, rev.w_i2r, iters=3, backend=backend)
            loss = loss + (Gn[:, :3, 3] - goal[:, :3, 3]).square().sum()
        t1 = time.perf_counter()
        loss.backward()
        return t1 - t0, time.perf_counter() - t1

    runs = [step() for _ in range(2)]  # the first one also pays for allocations; keep the faster
    fwd, bwd = min(runs, key=sum)
    return {"config": name, "backend": backend, "inner": inner, "forward_s": fwd, "backward_s": bwd,
            "step_s": fwd + bwd, "runs": runs}


def table(rows: list[dict]) -> str:
    head = (f"{'config':<20} {'backend':<7} {'crop':>8} {'params':>9} {'begin s':>8} {'(min)':>7} "
            f"{'revise s':>9} {'(min)':>7} {'cpu s':>7} {'outer s':>8} {'4x40 s':>7} {'(min)':>7} {'corr MB':>8}")
    lines = [head, "-" * len(head)]
    for r in rows:
        crop = f"{r['crop'][0]}x{r['crop'][1]}"
        lines.append(
            f"{r['config']:<20} {r['backend']:<7} {crop:>8} {r['parameters']:>9,} {r['begin_s']:>8.3f} "
            f"{r['begin_min_s']:>7.3f} {r['revise_s']:>9.4f} {r['revise_min_s']:>7.4f} {r['revise_cpu_s']:>7.3f} "
            f"{r['outer_s']:>8.3f} "
            f"{r['refine_4x40_s_extrapolated']:>7.1f} {r['refine_4x40_min_s_extrapolated']:>7.1f} "
            f"{r['corr_volume_MB']:>8.0f}"
        )
    return "\n".join(lines)


def candidates() -> dict[str, NetworkConfig]:
    """Alternatives weighed for ``small``: widths halved at the paper's crop, and the smaller crop alone."""
    small = NetworkConfig.small()
    return {
        "cand:half@240x320": replace(small, crop_height=240, crop_width=320),
        "cand:paper@160x224": replace(NetworkConfig.paper(), crop_height=160, crop_width=224),
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--inner", type=int, default=8, help="revises per timed outer loop")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--renders", type=int, default=7)
    p.add_argument("--candidates", action="store_true", help="also time the alternatives weighed for 'small'")
    p.add_argument("--configs", default="paper,small", help="comma-separated presets")
    p.add_argument("--train", action="store_true", help="also time one training step (forward + backward)")
    p.add_argument("--train-inner", type=int, default=3, help="revises in the timed training step")
    p.add_argument("--out", default="benchmarks/out/bench_model.json")
    p.add_argument("--threads", type=int, default=None,
                   help="torch (and native kernel) threads; 1 is steadiest when other jobs share the cores")
    a = p.parse_args(argv)
    if a.threads is not None:
        if a.threads < 1:
            p.error("--threads must be >= 1")
        torch.set_num_threads(a.threads)
    configs = {n: getattr(NetworkConfig, n)() for n in a.configs.split(",")}
    if a.candidates:
        configs.update(candidates())
    names = ["native", "torch"] if backends()["native"] else ["torch"]
    rows = bench(configs, names, a.inner, a.repeats, a.renders)
    train_rows = []
    if a.train:
        for name in a.configs.split(","):
            for backend in names:
                r = bench_train_step(name, configs[name], backend, a.train_inner, a.renders)
                train_rows.append(r)
                print(f"train step {name:<8} {backend:<7} forward {r['forward_s']:.2f} s  backward "
                      f"{r['backward_s']:.2f} s  ({r['inner']} revises + 3 BD-PnP steps each)", flush=True)
    print()
    print(table(rows))
    out = {
        "machine": {"platform": platform.platform(), "torch": torch.__version__, "threads": torch.get_num_threads()},
        "args": vars(a), "rows": rows, "train_step": train_rows,
    }
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=2) + "\n")
    text = table(rows) + "\n"
    for r in train_rows:
        text += (f"train step {r['config']:<8} {r['backend']:<7} forward {r['forward_s']:.2f} s  "
                 f"backward {r['backward_s']:.2f} s  ({r['inner']} revises + 3 BD-PnP steps each)\n")
    Path(a.out).with_suffix(".txt").write_text(text)
    print(f"\nwrote {a.out} and its .txt table")


if __name__ == "__main__":
    main()
