"""Do two installs' native kernels give the same bits? Outputs and gradients side by side.

    python benchmarks/kernels_equal_ab.py --install old=PY --install new=PY [--threads 1] [--out benchmarks/out/equal.json]

Each install (a Python interpreter with cir) runs the same inputs through the native
correlation lookup (all-pairs and on-the-fly), bilinear sampling and BD-PnP (RGB-D and
depth-as-variable), forward and backward, in float32 and float64, and saves every output.
The script then reports, per output, whether the two are ``torch.equal`` and their largest
difference. A build change that only re-vectorises (compiler flags, loop forms) must leave
every output equal: the refinement is then the same to the bit and its recall needs no re-run.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

_WORKER = r'''
import sys, torch
torch.set_num_threads(int(sys.argv[2]))
from cir.ops import CorrPyramid, bdpnp, bilinear_sample
try:
    from cir.testing import bdpnp_problem
except ImportError:
    from cir.ops.problems import bdpnp_problem

out = {}
g = torch.Generator().manual_seed(0)
for dtype in (torch.float32, torch.float64):
    t = str(dtype).split(".")[-1]
    # bilinear: coordinates inside, on the border, outside, at the padding's clamp
    B, C, H, W = 3, 4, 21, 29
    image = torch.rand(B, C, H, W, generator=g, dtype=dtype).requires_grad_(True)
    coords = (torch.rand(B, 17, 23, 2, generator=g, dtype=dtype) * torch.tensor([W + 8.0, H + 8.0], dtype=dtype) - 4)
    coords[0, 0, :5] = torch.tensor([[0.0, 0.0], [W - 1.0, H - 1.0], [-1.0, -1.0], [W, H], [-2.5, 3.0]], dtype=dtype)
    coords.requires_grad_(True)
    y = bilinear_sample(image, coords, backend="native")
    gi, gc = torch.autograd.grad(y, (image, coords), torch.randn(y.shape, generator=g, dtype=dtype))
    out[f"bilinear_{t}"], out[f"bilinear_grad_image_{t}"], out[f"bilinear_grad_coords_{t}"] = y.detach(), gi, gc
    one = image[:, :1].detach()
    y1 = bilinear_sample(one, coords, backend="native")
    out[f"bilinear_c1_grad_coords_{t}"] = torch.autograd.grad(y1, coords, torch.randn(y1.shape, generator=g, dtype=dtype))[0]
    # correlation lookup
    f1 = torch.randn(2, 16, 12, 16, generator=g, dtype=dtype).requires_grad_(True)
    f2 = torch.randn(2, 16, 12, 16, generator=g, dtype=dtype).requires_grad_(True)
    c = (torch.rand(2, 12, 16, 2, generator=g, dtype=dtype) * torch.tensor([18.0, 14.0], dtype=dtype) - 1)
    for mode in ("all_pairs", "on_the_fly"):
        y = CorrPyramid(f1, f2, num_levels=3, radius=2, mode=mode, backend="native")(c)
        g1, g2 = torch.autograd.grad(y, (f1, f2), torch.randn(y.shape, generator=g, dtype=dtype))
        out[f"corr_{mode}_{t}"], out[f"corr_{mode}_grad_f1_{t}"], out[f"corr_{mode}_grad_f2_{t}"] = y.detach(), g1, g2
    # BD-PnP, with depth and with depth as a variable
    for rgb in (False, True):
        p = bdpnp_problem(B=2, N=3, H=15, W=20, dtype=dtype, noise=0.3, holes=0.2, seed=4)
        args = [a.clone().requires_grad_(a.is_floating_point() and i >= 3) for i, a in enumerate(p.args())]
        G = bdpnp(*args, iters=4, depth_as_variable=rgb, backend="native")
        grads = torch.autograd.grad(G.sum(), [a for a in args if a.requires_grad], allow_unused=True)
        name = "bdpnp_rgb" if rgb else "bdpnp_rgbd"
        out[f"{name}_{t}"] = G.detach()
        for k, gr in enumerate(grads):
            if gr is not None:
                out[f"{name}_grad{k}_{t}"] = gr
torch.save(out, sys.argv[1])
'''


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--install", action="append", required=True, help="NAME=PYTHON, twice")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None, help="write the comparison here as JSON")
    args = ap.parse_args()
    if len(args.install) != 2 or any("=" not in s for s in args.install):
        ap.error("--install NAME=PYTHON must be given exactly twice")
    import torch  # noqa: the comparing interpreter needs torch only to read the files

    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        worker = Path(tmp) / "worker.py"
        worker.write_text(_WORKER)
        for spec in args.install:
            name, python = spec.split("=", 1)
            path = Path(tmp) / f"{name}.pt"
            subprocess.run([python, str(worker), str(path), str(args.threads)], check=True, cwd=tmp)
            results[name] = torch.load(path)
    (a, ra), (b, rb) = results.items()
    rows, all_equal = [], True
    for key in ra:
        equal = bool(torch.equal(ra[key], rb[key]))
        diff = float((ra[key] - rb[key]).abs().max()) if ra[key].numel() else 0.0
        all_equal &= equal
        rows.append({"output": key, "equal": equal, "max_abs_diff": diff})
        print(f"{key:40s} {'equal' if equal else 'DIFFERENT'}  max |{a} - {b}| = {diff:.3g}")
    print(f"{sum(r['equal'] for r in rows)} of {len(rows)} outputs equal to the bit ({a} against {b})")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"installs": args.install, "threads": args.threads, "rows": rows}, indent=1))
    sys.exit(0 if all_equal else 1)


if __name__ == "__main__":
    main()
