"""Rendering and synthetic-data speed.

Targets (on a 2-core x86-64 CPU):
  * 7 views at 320x240 of a 10k-face textured mesh in under 50 ms in total;
  * the synthetic generator at >= 2 images/s at 640x480 with 4 objects.

The render rows time ``Renderer.render`` for 7 and 13 views (RGB + depth, and
depth only) after a warm-up call, median over repeats. The synth row times
``cir.data.synth.generate`` end to end (rendering, sensor noise, PNG writing)
for a fixed number of images with exactly 4 annotated objects each.

``--cli``: instead, the ``cir synth`` command as a user runs it, start-up (imports, making and
writing the models) included: the defaults (10 images of 3-8 of 10 procedural objects) and the
rich variety with 40 objects, each ``--cli-repeats`` times (the median).

    PYTHONPATH=python python benchmarks/bench_data.py [--repeats 30] [--images 20]
    python benchmarks/bench_data.py --cli [--cli-repeats 3] [--name data_synth]

Prints a table and writes benchmarks/out/bench_data.json (``--cli``: NAME.json).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import tempfile
import time

import numpy as np
import trimesh
from PIL import Image

from cir.data.procedural import random_texture
from cir.data.synth import generate, random_rotation
from cir.render import Renderer


def textured_mesh(faces: int = 10000) -> trimesh.Trimesh:
    """A textured sphere-like mesh with exactly ``faces`` triangles (UVs by spherical mapping)."""
    m = trimesh.creation.icosphere(subdivisions=5, radius=0.05)  # 20480 faces
    m = trimesh.Trimesh(m.vertices, m.faces[:faces], process=False)
    m.remove_unreferenced_vertices()
    v = m.vertices / np.linalg.norm(m.vertices, axis=1, keepdims=True)
    uv = np.c_[np.arctan2(v[:, 1], v[:, 0]) / (2 * np.pi) + 0.5, np.arccos(np.clip(v[:, 2], -1, 1)) / np.pi]
    m.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(random_texture(np.random.default_rng(0), 512)))
    return m


def time_renders(repeats: int) -> list[dict]:
    mesh = textured_mesh()
    assert len(mesh.faces) == 10000
    rows = []
    for unlit in (False, True):
        rows += _time_renders(Renderer({1: mesh}, 320, 240, unlit=unlit), repeats, "unlit " if unlit else "")
    return rows


def _time_renders(r: Renderer, repeats: int, label: str) -> list[dict]:
    K = np.array([[400.0, 0, 159.5], [0, 400.0, 119.5], [0, 0, 1]])
    rng = np.random.default_rng(0)
    rows = []
    for views in (7, 13):
        poses = np.stack([np.eye(4)] * views)
        for i in range(views):
            poses[i, :3, :3] = random_rotation(rng)
            poses[i, :3, 3] = [rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), rng.uniform(0.2, 0.4)]
        for rgb in ((True, False) if not label else (True,)):
            out = r.render(1, poses, K, rgb=rgb)  # warm-up: uploads buffers, compiles shaders
            assert out.mask.any(axis=(1, 2)).all()
            times = []
            for _ in range(repeats):
                t = time.perf_counter()
                r.render(1, poses, K, rgb=rgb)
                times.append(time.perf_counter() - t)
            rows.append({"what": f"render {views} views 320x240, 10k-face textured, {label + 'rgb+depth' if rgb else 'depth only'}",
                         "views": views, "rgb": rgb, "unlit": bool(label), "median_ms": 1e3 * statistics.median(times),
                         "min_ms": 1e3 * min(times), "max_ms": 1e3 * max(times)})
    return rows


def time_synth(images: int) -> dict:
    out = tempfile.mkdtemp(prefix="bench_synth_")
    try:
        t = time.perf_counter()
        summary = generate(out, scenes=1, images=images, seed=0, width=640, height=480, objects_per_image=(4, 4), progress=False)
        total = time.perf_counter() - t  # includes making and writing the 10 procedural models
    finally:
        shutil.rmtree(out, ignore_errors=True)
    assert summary.instances == 4 * images
    return {"what": f"cir synth, {images} images 640x480 x 4 objects (incl. making models)", "images": images,
            "seconds": total, "images_per_s": images / total}


SYNTH_COMMANDS = {
    "basic": ["--images", "10"],
    "rich": ["--images", "20", "--variety", "rich", "--num-objects", "40"],
}


# Runs ``cir`` from another source tree (its python/ folder, with cir/_native*.so in it): the editable
# install's import hook is taken out first, so that tree's cir is the one imported.
_FROM_TREE = ("import runpy, sys; sys.meta_path = [f for f in sys.meta_path if 'editable' not in "
              "type(f).__module__.lower()]; sys.path.insert(0, sys.argv.pop(1)); "
              "runpy.run_module('cir', run_name='__main__', alter_sys=True)")


def time_synth_cli(repeats: int, baseline: str | None = None) -> list[dict]:
    """Wall time of ``cir synth`` in a fresh process per run, start-up included (median of ``repeats``).

    ``baseline``: a source tree's python/ folder whose ``cir synth`` runs interleaved with this one's
    (the order alternating each repeat), so the two share the machine's drift."""
    import subprocess
    import sys

    versions = {"current": [sys.executable, "-m", "cir"]}
    if baseline:
        versions = {"baseline": [sys.executable, "-c", _FROM_TREE, baseline], **versions}
    rows = []
    for variety, extra in SYNTH_COMMANDS.items():
        if variety == "rich" and baseline:
            versions_here = {"current": versions["current"]}  # the rich variety is new
        else:
            versions_here = versions
        times: dict[str, list[float]] = {v: [] for v in versions_here}
        for r in range(repeats):
            order = list(versions_here) if r % 2 == 0 else list(versions_here)[::-1]
            for version in order:
                out = tempfile.mkdtemp(prefix="bench_synth_cli_")
                try:
                    t = time.perf_counter()
                    subprocess.run([*versions_here[version], "synth", os.path.join(out, "ds"), *extra, "--quiet"],
                                   check=True, capture_output=True)
                    times[version].append(time.perf_counter() - t)
                finally:
                    shutil.rmtree(out, ignore_errors=True)
        images = int(extra[1])
        for version, ts in times.items():
            seconds = statistics.median(ts)
            rows.append({"variety": variety, "version": version, "command": "cir synth OUT " + " ".join(extra),
                         "images": images, "seconds": seconds, "images_per_s": images / seconds, "times_s": ts,
                         "loadavg_end": list(os.getloadavg())})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--images", type=int, default=20)
    parser.add_argument("--cli", action="store_true", help="time the cir synth command, start-up included")
    parser.add_argument("--cli-repeats", type=int, default=3)
    parser.add_argument("--name", default="data_synth", help="--cli: the JSON's name in benchmarks/out")
    parser.add_argument("--baseline", default=None, metavar="PYTHON_DIR",
                        help="--cli: also time another source tree's cir synth (its python/ folder, with the "
                             "native extension copied into cir/), interleaved with this one")
    args = parser.parse_args()
    if args.cli:
        rows = time_synth_cli(args.cli_repeats, args.baseline)
        for row in rows:
            print(f"{row['version']:9s} {row['command']:60s} {row['images_per_s']:6.2f} img/s "
                  f"({row['seconds']:.1f} s, start-up included)")
        out = os.path.join(os.path.dirname(os.path.abspath(__file__)), "out")
        os.makedirs(out, exist_ok=True)
        path = os.path.join(out, f"{args.name}.json")
        command = ("python benchmarks/bench_data.py --cli"
                   + (f" --cli-repeats {args.cli_repeats}" if args.cli_repeats != 3 else "")
                   + (" --baseline OLD/python" if args.baseline else ""))
        with open(path, "w") as f:
            json.dump({"command": command, "dataset": {}, "machine": {"platform": platform.platform(),
                                                                       "cpus": os.cpu_count()},
                       "rows": rows}, f, indent=1)
        print(f"wrote {path}")
        return

    renders = time_renders(args.repeats)
    synth = time_synth(args.images)

    print(f"{'benchmark':72s} {'median':>10s} {'min':>8s} {'max':>8s}")
    for row in renders:
        print(f"{row['what']:72s} {row['median_ms']:8.1f}ms {row['min_ms']:6.1f}ms {row['max_ms']:6.1f}ms")
    print(f"{synth['what']:72s} {synth['images_per_s']:6.2f} img/s ({synth['seconds']:.1f} s total)")
    seven = next(r for r in renders if r["views"] == 7 and r["rgb"] and not r["unlit"])
    print(f"target 7 views < 50 ms: {'met' if seven['median_ms'] < 50 else 'NOT met'} ({seven['median_ms']:.1f} ms); "
          f"target synth >= 2 img/s: {'met' if synth['images_per_s'] >= 2 else 'NOT met'} ({synth['images_per_s']:.2f} img/s)")

    os.makedirs(os.path.join(os.path.dirname(__file__), "out"), exist_ok=True)
    path = os.path.join(os.path.dirname(__file__), "out", "bench_data.json")
    with open(path, "w") as f:
        json.dump({"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                               "gl_platform": os.environ.get("PYOPENGL_PLATFORM")},
                   "render": renders, "synth": synth}, f, indent=1)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
