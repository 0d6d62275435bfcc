"""Two installs of cir timed against each other, interleaved: bench_kernels.py run alternately in each.

    python benchmarks/bench_kernels_ab.py --install old=/path/to/old/venv/bin/python \\
        --install new=/path/to/new/venv/bin/python [--rounds 6] [--repeats 3] [--on-the-fly] [--out DIR]

One bench_kernels run per install per round, in the order A B, then B A, so a slow phase of the
machine falls on both. This file's bench_kernels.py runs in each install's interpreter (its
``import cir`` is that install's). Per kernel it reports each install's median native time and
speed-up over its own torch twin, and the paired figure: the median over rounds of
new speed-up / old speed-up, with the number of rounds in which the new one was lower. Runs one
after the other on a shared machine drift by up to 30%; pairing within a round removes most of it.

Writes DIR/kernels_ab.json (every run) and DIR/kernels_ab.md (the table).
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from _report import write_report

HERE = Path(__file__).resolve().parent


def parse_install(spec: str) -> tuple[str, str]:
    name, sep, python = spec.partition("=")
    if not sep or not name or not python:
        raise SystemExit(f"--install: {spec!r} is not NAME=PYTHON")
    if not Path(python).is_file():
        raise SystemExit(f"--install {name}: {python} is not a file")
    return name, python


def run_once(python: str, repeats: int, tmp: Path, tag: str, on_the_fly: bool, only: str | None) -> dict:
    out = tmp / f"{tag}.json"
    cmd = [python, str(HERE / "bench_kernels.py"), "--repeats", str(repeats), "--skip-memory", "--out", str(out)]
    if not on_the_fly:
        cmd.append("--skip-on-the-fly-torch")
    if only:
        cmd += ["--only", only]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp)
    if done.returncode != 0:
        raise SystemExit(f"bench_kernels failed in {python} (rc {done.returncode}):\n{done.stderr[-2000:]}")
    return json.loads(out.read_text())


def summarise(runs: dict[str, list[dict]], old: str, new: str) -> list[dict]:
    names = [r["name"] for r in runs[old][0]["rows"]]
    rows = []
    for name in names:
        def series(install, key):
            return [next(k[key] for k in run["rows"] if k["name"] == name) for run in runs[install]]
        row = {"name": name}
        for install in (old, new):
            row[f"{install}_native_ms"] = statistics.median(series(install, "native_ms"))
            row[f"{install}_speedup"] = statistics.median(series(install, "speedup"))
        paired = [n / o for n, o in zip(series(new, "speedup"), series(old, "speedup"))]
        native = [n / o for n, o in zip(series(new, "native_ms"), series(old, "native_ms"))]
        row["paired_speedup_ratio"] = statistics.median(paired)
        row["paired_speedup_ratio_range"] = [min(paired), max(paired)]
        row["paired_native_time_ratio"] = statistics.median(native)
        row["rounds_new_speedup_lower"] = sum(p < 1 for p in paired)
        rows.append(row)
    return rows


def table(rows: list[dict], old: str, new: str, rounds: int) -> str:
    head = (f"| kernel | {old} native ms | {new} native ms | {new}/{old} time | {old} speed-up | "
            f"{new} speed-up | paired speed-up ratio (range) | rounds {new} lower |")
    lines = [head, "|" + "---|" * 8]
    for r in rows:
        lo, hi = r["paired_speedup_ratio_range"]
        lines.append(f"| {r['name']} | {r[old + '_native_ms']:.2f} | {r[new + '_native_ms']:.2f} | "
                     f"{r['paired_native_time_ratio']:.2f} | {r[old + '_speedup']:.1f}x | {r[new + '_speedup']:.1f}x | "
                     f"{r['paired_speedup_ratio']:.2f} ({lo:.2f}-{hi:.2f}) | {r['rounds_new_speedup_lower']} of {rounds} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--install", action="append", required=True, help="NAME=PYTHON, twice: the old one first")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=3, help="bench_kernels --repeats of each run")
    ap.add_argument("--on-the-fly", action="store_true",
                    help="also the on-the-fly lookup (its torch twin takes ~20 s a run)")
    ap.add_argument("--only", default=None, help="bench_kernels --only: a subset of corr, on_the_fly, bilinear, bdpnp")
    ap.add_argument("--out", default="benchmarks/out")
    args = ap.parse_args(argv)
    if len(args.install) != 2:
        raise SystemExit(f"--install: give exactly two (old, then new), got {len(args.install)}")
    if args.rounds < 1 or args.repeats < 1:
        raise SystemExit("--rounds and --repeats must be >= 1")
    installs = dict(parse_install(s) for s in args.install)
    if len(installs) != 2:
        raise SystemExit("--install: the two names must differ")
    old, new = installs
    runs: dict[str, list[dict]] = {old: [], new: []}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.rounds):
            for name in ((old, new) if i % 2 == 0 else (new, old)):
                runs[name].append(run_once(installs[name], args.repeats, Path(tmp), f"{name}{i}", args.on_the_fly, args.only))
                print(f"round {i + 1}/{args.rounds}: {name} done", flush=True)
    rows = summarise(runs, old, new)
    text = table(rows, old, new, args.rounds)
    print(text)
    result = {"command": " ".join(["python benchmarks/bench_kernels_ab.py"] + (argv or sys.argv[1:])),
              "installs": installs, "rounds": args.rounds, "repeats": args.repeats,
              "summary": rows, "runs": runs}
    write_report(args.out, "kernels_ab", result, f"bench_kernels: {old} against {new}, interleaved", text)
    print(f"\nwrote {args.out}/kernels_ab.json and .md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
