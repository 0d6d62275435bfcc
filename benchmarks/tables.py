"""Regenerate the tables of benchmarks/README.md from the JSON results kept beside it.

Each table sits between ``<!-- table:NAME -->`` and ``<!-- /table:NAME -->`` in the README and is
made from the JSON files its builder names; nothing in a table is typed by hand.

    python benchmarks/tables.py          # rewrite the tables
    python benchmarks/tables.py --check  # exit 1 if a table differs from its JSON (the tests run this)
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import re
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
README = os.path.join(HERE, "README.md")
FAST_PATH = os.path.join(HERE, "fast_path")

REFINE_KEYS = ("method", "variant", "mode", "preset", "threads", "objects", "ar_after", "s_per_object")
ESTIMATE_KEYS = ("method", "mode", "hypotheses", "refine_top", "fine_top", "pick", "ar", "s_per_image",
                 "symmetric_textured_within_15deg")


def _load(pattern: str) -> list[tuple[str, dict]]:
    return [(os.path.basename(p), json.load(open(p))) for p in sorted(glob.glob(os.path.join(FAST_PATH, pattern)))]


def _check_rows(name: str, result: dict, keys: tuple[str, ...]) -> None:
    if not isinstance(result.get("command"), str) or not isinstance(result.get("rows"), list) or not result["rows"]:
        raise ValueError(f"{name}: expected a 'command' string and a non-empty 'rows' list")
    for i, row in enumerate(result["rows"]):
        missing = [k for k in keys if k not in row]
        if missing:
            raise ValueError(f"{name}: rows[{i}] lacks {missing}")


def _set_name(result: dict) -> str:
    data = result["dataset"]
    name = "pybullet meshes" if "pb" in os.path.basename(data["root"].rstrip("/")) else f"seed {data['seed']}"
    return name + (f" ({data['scenes']} scene)" if data.get("scenes") == 1 else "")


def _schedule(config: dict) -> str:
    """A row's loops as run: outer x inner, views, crop, and the options that were on."""
    per_loop = lambda v: "/".join(map(str, v)) if isinstance(v, (list, tuple)) else str(v)  # noqa: E731
    return (f"{config['outer_loops']} x {per_loop(config['inner_loops'])}, {per_loop(config['views'])} views, "
            f"{'x'.join(map(str, config['crop_size']))}"
            + (f", first {config['coarse_loops']} by DIS" if config.get("coarse_loops") else "")
            + (f", skip {config['skip_mm']:g} mm" if config.get("skip_mm") else ""))


def refine_table() -> str:
    """AR and time per object of every refinement row, with its time against DIS's in the same run."""
    lines = ["| test set | mode | method | variant | schedule | objects | AR | s/object | x DIS (same run) | command |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, result in _load("refine_*.json"):
        _check_rows(name, result, REFINE_KEYS)
        rows = result["rows"]
        for r in rows:
            dis = next((q for q in rows if q["method"] == "dis" and q["mode"] == r["mode"]
                        and q["threads"] == r["threads"]), None)
            ratio = f"{r['s_per_object'] / dis['s_per_object']:.1f}x" if dis else "—"
            variant = r["preset"] if r["variant"] in ("base", "") else r["variant"]
            lines.append(f"| {_set_name(result)} | {r['mode']} | {r['method']} | {variant} | {_schedule(r['config'])} | "
                         f"{r['objects']} | "
                         f"**{r['ar_after']:.3f}** | {r['s_per_object']:.2f} | {ratio} | `{result['command']}` |")
    return "\n".join(lines)


def estimate_table() -> str:
    """AR, seconds per image and the shape-symmetric textured objects' rotations, per estimator row."""
    lines = ["| test set | mode | method | refined | pick | AR | s/image | rotations within 15° (symmetric shape, "
             "textured) | command |", "|---|---|---|---|---|---|---|---|---|"]
    for name, result in _load("estimate_*.json"):
        _check_rows(name, result, ESTIMATE_KEYS)
        for r in result["rows"]:
            refined = f"top {r['refine_top']}" + (f" by DIS, best {r['fine_top']} by {r['method']}"
                                                   if r.get("fine_top") else f" by {r['method']}")
            sym = r["symmetric_textured_within_15deg"]
            share = f"{sym['share']:.2f} of {sym['count']}" if sym["count"] else "—"
            seconds = f"{r['s_per_image']:.1f}" if r.get("s_per_image") is not None else "(same run)"
            app = "" if r.get("appearance_weight", 0) else ", no appearance"
            lines.append(f"| {_set_name(result)} | {r['mode']} | {r['method']}{app} | {refined} | {r['pick']} | "
                         f"**{r['ar']:.3f}** | {seconds} | {share} | `{result['command']}` |")
    return "\n".join(lines)


def levers_table() -> str:
    """The schedule variants tried on the way (levers/*.json), each row's loops as run."""
    lines = ["| method | variant | schedule | AR | s/object (loaded) | inner iterations/object | command |",
             "|---|---|---|---|---|---|---|"]
    for name, result in _load(os.path.join("levers", "*.json")):
        _check_rows(name, result, REFINE_KEYS)
        for r in result["rows"]:
            lines.append(f"| {r['method']} | {r['variant']} | {_schedule(r['config'])} | **{r['ar_after']:.3f}** | "
                         f"{r['s_per_object']:.2f} | {r['iterations_per_object']:.1f} | `{result['command']}` |")
    return "\n".join(lines)


TABLES = {"fast_path_refine": refine_table, "fast_path_estimate": estimate_table, "fast_path_levers": levers_table}


def render(text: str) -> str:
    for name, build in TABLES.items():
        pattern = re.compile(rf"(<!-- table:{name} -->\n)(?:.*?\n)?(<!-- /table:{name} -->)", re.S)
        if not pattern.search(text):
            raise ValueError(f"{README}: no <!-- table:{name} --> ... <!-- /table:{name} --> block")
        text = pattern.sub(lambda m: m.group(1) + build() + "\n" + m.group(2), text)
    return text


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args()
    with open(README) as f:
        text = f.read()
    new = render(text)
    if args.check:
        if new != text:
            print(f"{README}: tables differ from their JSON; run python benchmarks/tables.py", file=sys.stderr)
            return 1
        return 0
    with open(README, "w") as f:
        f.write(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
