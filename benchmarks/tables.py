"""Regenerate the tables of benchmarks/README.md from the JSON results of the current version.

Results are kept per release in ``benchmarks/results/<version>/`` (the version in pyproject.toml):
``refine_*.json`` (bench_refine.py), ``estimate_*.json`` (bench_estimate.py),
``levers/*.json`` (bench_refine.py variants) and ``sweeps/*.json`` (sweep_stop.py). Each table sits between ``<!-- table:NAME -->`` and
``<!-- /table:NAME -->`` in the README and is made from the JSON files its builder names; nothing
in a table is typed by hand. Every file is checked against :data:`SCHEMA` first.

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

from _report import schedule_text

HERE = os.path.dirname(os.path.abspath(__file__))
README = os.path.join(HERE, "README.md")


def package_version() -> str:
    """The ``version`` of pyproject.toml (read as text: no install needed)."""
    with open(os.path.join(os.path.dirname(HERE), "pyproject.toml")) as f:
        match = re.search(r'^version\s*=\s*"([^"]+)"', f.read(), re.M)
    if not match:
        raise ValueError("pyproject.toml: no version")
    return match.group(1)


RESULTS = os.path.join(HERE, "results", package_version())

NUMBER = (int, float)
# key -> type (or tuple of types) of every result file and of each of its rows; a row may hold more
RESULT_KEYS = {"command": str, "dataset": dict, "machine": dict, "rows": list}
REFINE_ROW = {"method": str, "variant": str, "mode": str, "preset": str, "threads": int, "objects": int,
              "ar_after": NUMBER, "ar_before": NUMBER, "s_per_object": NUMBER, "iterations_per_object": NUMBER,
              "config": dict}
ESTIMATE_ROW = {"method": str, "mode": str, "hypotheses": int, "refine_top": int, "pick": str, "ar": NUMBER,
                "s_per_image": (NUMBER, type(None)), "symmetric_textured_within_15deg": dict}
DATA_ROW = {"variety": str, "version": str, "command": str, "images": int, "seconds": NUMBER, "images_per_s": NUMBER}
KERNEL_ROW = {"name": str, "native_ms": NUMBER, "torch_ms": NUMBER, "speedup": NUMBER,
              "target": (NUMBER, type(None)), "machine_bound_ms": NUMBER}
TRACK_ROW = {"method": str, "variant": str, "threads": int, "auc_add": NUMBER, "auc_adds": NUMBER,
             "object_frames": int, "seconds": NUMBER, "object_frames_per_s": NUMBER, "returns": int, "recovered": int}
SWEEP_ROW = {"criterion": str, "threshold": (NUMBER, type(None)), "unit": (str, type(None)), "ar": NUMBER,
             "outer_loops_per_object": NUMBER, "cost_share": NUMBER}
SCHEMA = {"track_*.json": TRACK_ROW, os.path.join("sweeps", "*.json"): SWEEP_ROW, "refine_*.json": REFINE_ROW, "estimate_*.json": ESTIMATE_ROW, os.path.join("levers", "*.json"): REFINE_ROW,
          "data_*.json": DATA_ROW, "kernels*.json": KERNEL_ROW}


def _types(t) -> tuple:
    out = ()
    for x in t if isinstance(t, tuple) else (t,):
        out += _types(x) if isinstance(x, tuple) else (x,)
    return out


def check_result(name: str, result: object, row_keys: dict) -> None:
    """Raise ValueError naming the file, the row and the key that do not match the schema."""
    if not isinstance(result, dict):
        raise ValueError(f"{name}: expected a JSON object, got {type(result).__name__}")
    for key, t in RESULT_KEYS.items():
        if not isinstance(result.get(key), _types(t)):
            raise ValueError(f"{name}: expected a {key!r} of type {t.__name__}, got {result.get(key)!r:.60}")
    if not result["rows"]:
        raise ValueError(f"{name}: 'rows' is empty")
    for i, row in enumerate(result["rows"]):
        missing = [k for k in row_keys if k not in row]
        if missing:
            raise ValueError(f"{name}: rows[{i}] lacks {missing}")
        for key, t in row_keys.items():
            types = _types(t)
            value = row[key]
            if not isinstance(value, types) or (isinstance(value, bool) and bool not in types):
                raise ValueError(f"{name}: rows[{i}][{key!r}] = {value!r:.60} is not "
                                 f"{' or '.join(x.__name__ for x in types)}")


def results(pattern: str) -> list[tuple[str, dict]]:
    """(file name, checked result) of the current version's files matching ``pattern`` (a SCHEMA key)."""
    out = []
    for path in sorted(glob.glob(os.path.join(RESULTS, pattern))):
        name = os.path.relpath(path, RESULTS)
        with open(path) as f:
            result = json.load(f)
        check_result(name, result, SCHEMA[pattern])
        out.append((name, result))
    return out


def _set_name(result: dict) -> str:
    data = result["dataset"]
    name = "pybullet meshes" if "pb" in os.path.basename(data["root"].rstrip("/")) else f"seed {data['seed']}"
    return name + (f" ({data['scenes']} scene)" if data.get("scenes") == 1 else "")


def _table(columns: list[str], pattern: str, cells, rows=lambda result: result["rows"],
           commands=lambda result: f"`{result['command']}`") -> str:
    """A markdown table: ``columns``, then for each row of every file matching ``pattern`` its
    ``cells(result, row)`` and ``commands(result)``, the command(s) that made the file."""
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for _, result in results(pattern):
        for r in rows(result):
            lines.append("| " + " | ".join([*cells(result, r), commands(result)]) + " |")
    return "\n".join(lines)


def _same_run(rows: list, r: dict, **match) -> dict | None:
    """The row of the same run that ``r`` is measured against (the first whose keys equal ``match``
    and ``r``'s own values of the keys given as None)."""
    return next((q for q in rows if all(q[k] == (r[k] if v is None else v) for k, v in match.items())), None)


def refine_table() -> str:
    """AR and time per object of every refinement row, with its time against DIS's in the same run."""
    def cells(result, r):
        dis = _same_run(result["rows"], r, method="dis", mode=None, threads=None)
        variant = r["preset"] if r["variant"] in ("base", "") else r["variant"]
        return [_set_name(result), r["mode"], r["method"], variant, schedule_text(r["config"]), str(r["objects"]),
                f"**{r['ar_after']:.3f}**", f"{r['s_per_object']:.2f}",
                f"{r['s_per_object'] / dis['s_per_object']:.1f}x" if dis else "—"]
    return _table(["test set", "mode", "method", "variant", "schedule", "objects", "AR", "s/object",
                   "x DIS (same run)", "command"], "refine_*.json", cells)


def _coarse(r: dict) -> str:
    """How DIS ran in a funnel row, where it ran other than on the funnel's default: its views per loop,
    and how many hypotheses its later loops kept."""
    parts = []
    views = (r.get("coarse_schedule") or {}).get("num_views")
    if isinstance(views, list):
        parts.append("/".join(map(str, views)) + " views")
    if r.get("coarse_keep"):
        parts.append(f"later loops on the best {r['coarse_keep']}")
    return f" ({', '.join(parts)})" if parts else ""


def estimate_table() -> str:
    """AR, seconds per image and the shape-symmetric textured objects' rotations, per estimator row."""
    def cells(result, r):
        refined = f"top {r['refine_top']}" + (f" by DIS{_coarse(r)}, best {r['fine_top']} by {r['method']}"
                                               if r.get("fine_top") else f" by {r['method']}")
        if r.get("fine_top") and r.get("fine_schedule") and r["mode"] == "rgbd":  # RGB keeps its schedule
            refined += " (" + ", ".join(f"{k}={v}" for k, v in r["fine_schedule"].items()) + ")"
        if r.get("fine_top") and r.get("accept_score") is not None:
            refined += f" where DIS agrees < {r['accept_score']:g}"
        sym = r["symmetric_textured_within_15deg"]
        app = "" if r.get("appearance_weight", 0) else ", no appearance"
        return [_set_name(result), r["mode"], f"{r['method']}{app}", refined, r["pick"], f"**{r['ar']:.3f}**",
                f"{r['s_per_image']:.1f}" if r.get("s_per_image") is not None else "(same run)",
                f"{sym['share']:.2f} of {sym['count']}" if sym["count"] else "—"]
    return _table(["test set", "mode", "method", "refined", "pick", "AR", "s/image",
                   "rotations within 15° (symmetric shape, textured)", "command"], "estimate_*.json", cells)


def levers_table() -> str:
    """The schedule variants tried on the way (levers/*.json), each row's loops as run."""
    return _table(["test set", "mode", "method", "variant", "schedule", "AR", "s/object (loaded)", "inner iterations/object",
                   "command"], os.path.join("levers", "*.json"),
                  lambda result, r: [_set_name(result), r["mode"], r["method"], r["variant"], schedule_text(r["config"]), f"**{r['ar_after']:.3f}**",
                                     f"{r['s_per_object']:.2f}", f"{r['iterations_per_object']:.1f}"])


def sweep_table() -> str:
    """Adaptive skips swept from one run per set (sweeps/*.json): recall and the share of the schedule run."""
    def cells(result, r):
        threshold = "every loop" if r["threshold"] is None else f"{r['criterion']}, {r['threshold']:g} {r['unit']}"
        return [_set_name(result), result["mode"], result["method"], result["schedule"], threshold, f"**{r['ar']:.3f}**",
                f"{r['outer_loops_per_object']:.2f}", f"{r['cost_share']:.2f}"]

    def commands(result):  # the run that recorded the trace, then its analysis
        recorded = f"`{result['recorded_with']}`, then " if result.get("recorded_with") else ""
        return recorded + f"`{result['command']}`"
    return _table(["test set", "mode", "method", "schedule", "skip", "AR", "outer loops/object", "cost share",
                   "command"], os.path.join("sweeps", "*.json"), cells, commands=commands)


def data_table() -> str:
    """``cir synth``'s images per second, start-up included, each version of a run side by side."""
    def cells(result, r):
        base = _same_run(result["rows"], r, version="baseline", command=None)
        return [f"`{r['command']}`", r["version"], str(r["images"]), f"{r['seconds']:.1f}",
                f"**{r['images_per_s']:.2f}**", f"{r['images_per_s'] / base['images_per_s']:.2f}x" if base else "—"]
    return _table(["command", "version", "images", "s (start-up included)", "images/s", "x baseline (same run)",
                   "run by"], "data_*.json", cells)


def kernels_table() -> str:
    """Each native kernel against its torch twin (same run)."""
    def cells(result, r):
        return [r["name"], f"{r['native_ms']:.2f}", f"{r['torch_ms']:.2f}", f"**{r['speedup']:.1f}x**",
                f"{r['target']:g}x" if r["target"] else "—", f"{r['machine_bound_ms']:.2f}",
                f"{r['native_ms'] / r['machine_bound_ms']:.1f}" if r["machine_bound_ms"] else "—"]
    return _table(["kernel", "native ms", "torch twin ms", "speed-up", "target", "machine bound ms", "native / bound",
                   "command"], "kernels*.json", cells)


def kernels_memory_table() -> str:
    """Peak memory the correlation adds: computed on the fly against the all-pairs volume."""
    def phases(result):
        memory = result.get("peak_memory_bytes")
        return [(phase, memory) for phase in ("forward", "forward_backward")] if memory else []

    def cells(result, item):
        phase, memory = item
        return [phase.replace("_", " + "), f"{memory[phase + '_on_the_fly'] / 2**20:.0f}",
                f"{memory[phase + '_all_pairs'] / 2**20:.0f}", f"**{memory[phase + '_ratio']:.3f}**"]
    return _table(["correlation", "on the fly MiB", "all pairs MiB", "ratio", "command"], "kernels*.json", cells,
                  rows=phases)


def track_table() -> str:
    """AUC of ADD / ADD-S, re-acquisition and object-frames per second of each tracker row."""
    def cells(result, r):
        data = result["dataset"]
        most = "—" if r.get("frames_to_recover_max") is None else str(r["frames_to_recover_max"])
        return [f"seed {data['seed']}, {data['scenes']} x {data['frames']} frames, {data['objects']} objects",
                r["method"], r.get("mode", "rgbd"), r["variant"], str(r["threads"]), f"**{100 * r['auc_add']:.1f}**",
                f"**{100 * r['auc_adds']:.1f}**",
                "—" if r.get("auc_add_s") is None else f"**{100 * r['auc_add_s']:.1f}**", f"{r['object_frames_per_s']:.2f}",
                f"{r['recovered']} of {r['returns']} ({most})"]
    return _table(["sequences", "method", "mode", "variant", "threads", "AUC ADD", "AUC ADD-S", "AUC ADD(-S)",
                   "object-frames/s",
                   "re-acquired (most frames)", "command"], "track_*.json", cells)


TABLES = {"kernels": kernels_table, "kernels_memory": kernels_memory_table, "data_synth": data_table,
          "track": track_table, "fast_path_refine": refine_table, "fast_path_estimate": estimate_table,
          "fast_path_levers": levers_table, "fast_path_skip": sweep_table}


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
