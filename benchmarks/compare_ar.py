"""Whether one refinement beats another on the same held-out set: a paired bootstrap of the AR.

    python benchmarks/compare_ar.py A.json[:METHOD[:VARIANT]] B.json[:METHOD[:VARIANT]] [--resamples 10000]

Each side names a ``bench_refine.py`` JSON and, where it holds several rows, the row's method and
variant (the rows' RGB-D mode is taken unless ``--mode rgb``). Both rows must come from the same
test set and noise. Prints AR(B) - AR(A) with its 95 % interval over resamples of the targets,
and the share of resamples where B is higher. Rows written before ``targets`` was kept
(each target's share of the AR) cannot be compared: re-run them.
"""
from __future__ import annotations

import argparse
import json
import sys

from cir.eval import paired_difference


def _row(spec: str, mode: str) -> dict:
    path, *rest = spec.split(":")
    method = rest[0] if rest else None
    variant = rest[1] if len(rest) > 1 else None
    try:
        with open(path) as f:
            rows = json.load(f)["rows"]
    except (OSError, ValueError, KeyError) as err:
        raise SystemExit(f"compare_ar: cannot read the rows of {path!r}: {err}")
    chosen = [r for r in rows if r.get("mode") == mode and (method is None or r.get("method") == method)
              and (variant is None or r.get("variant") == variant)]
    if len(chosen) != 1:
        have = sorted({f"{r.get('method')}:{r.get('variant')} ({r.get('mode')})" for r in rows})
        raise SystemExit(f"compare_ar: {spec!r} matches {len(chosen)} {mode} rows of {path}; name one of {have}")
    if "targets" not in chosen[0]:
        raise SystemExit(f"compare_ar: the row {spec!r} has no per-target scores (written before they were kept); "
                         "re-run bench_refine.py")
    return chosen[0]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("a", help="the baseline: FILE.json[:METHOD[:VARIANT]]")
    parser.add_argument("b", help="the candidate: FILE.json[:METHOD[:VARIANT]]")
    parser.add_argument("--mode", default="rgbd", choices=("rgbd", "rgb"))
    parser.add_argument("--resamples", type=int, default=10000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    a, b = _row(args.a, args.mode), _row(args.b, args.mode)
    try:
        d = paired_difference(a["targets"], b["targets"], resamples=args.resamples, seed=args.seed)
    except ValueError as err:
        raise SystemExit(f"compare_ar: {err}")
    print(f"A {args.a}: AR {d.ar_a:.3f}\nB {args.b}: AR {d.ar_b:.3f}\n"
          f"B - A {d.difference:+.3f}, {d.level:.0%} interval [{d.low:+.3f}, {d.high:+.3f}] over {d.resamples} "
          f"resamples of {d.targets} targets ({d.instances} instances); B higher in {d.b_better:.1%}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
