"""The test set a benchmark runs on: generated from its size and seed, or reused from ``--data``.

A reused set keeps the size it was made with, so the report describes what the folder holds, not
what ``--scenes`` / ``--images`` asked for, and a size that disagrees with the folder is refused.
"""
from __future__ import annotations

import argparse
import os
import tempfile
from collections import Counter

from cir.data.bop import BopDataset
from cir.data.synth import generate

DEFAULT_SCENES = 2
DEFAULT_IMAGES = 5


def add_dataset_arguments(ap: argparse.ArgumentParser, *, seed: int = 7, seed_help: str = "synthetic data seed") -> None:
    ap.add_argument("--scenes", type=int, default=None,
                    help=f"scenes of a generated set (default {DEFAULT_SCENES}; a --data folder keeps its own)")
    ap.add_argument("--images", type=int, default=None,
                    help=f"images per scene of a generated set (default {DEFAULT_IMAGES})")
    ap.add_argument("--seed", type=int, default=seed, help=seed_help)
    ap.add_argument("--data", default=None, help="reuse/keep the synthetic dataset here")


def open_test_set(args: argparse.Namespace, *, images_flag: str = "--images", default_images: int = DEFAULT_IMAGES,
                  prefix: str = "cir_bench_refine", **generate_options) -> tuple[BopDataset, dict]:
    """The dataset, and the report's description of it (``scenes`` and ``images_per_scene`` as held).

    ``images_flag`` names the script's images-per-scene flag (bench_track's ``--frames``); ``generate_options``
    go to :func:`cir.data.synth.generate` when the set is made here.
    """
    asked_images = getattr(args, images_flag.lstrip("-"))
    scenes = DEFAULT_SCENES if args.scenes is None else args.scenes
    images = default_images if asked_images is None else asked_images
    root = args.data or os.path.join(tempfile.gettempdir(), f"{prefix}_{scenes}x{images}_s{args.seed}")
    generated = not os.path.isfile(os.path.join(root, "test_targets_bop19.json"))
    if generated:
        generate(root, scenes=scenes, images=images, seed=args.seed, progress=False, **generate_options)
    ds = BopDataset(root)
    held = held_size(ds)
    refuse_other_size(root, held, {"--scenes": (args.scenes, "scenes"), images_flag: (asked_images, "images_per_scene")})
    # a reused set's seed is the one given (the tables name a set by it)
    return ds, {"root": root, **held, "seed": args.seed, "generated": generated}


def held_size(ds: BopDataset) -> dict:
    """The scenes a dataset holds and its images per scene (a list where scenes differ)."""
    per_scene = sorted(set(Counter(s for s, _ in ds.image_keys).values()))
    return {"scenes": len(ds.scene_ids), "images_per_scene": per_scene[0] if len(per_scene) == 1 else per_scene}


def refuse_other_size(root: str, held: dict, asked: dict[str, tuple]) -> None:
    """Exit, naming the flag, where a size asked for (``flag: (value or None, key of held)``) is not the one held."""
    for flag, (value, key) in asked.items():
        if value is not None and value != held[key]:
            raise SystemExit(f"{flag} {value}: the test set in {root} holds {held[key]} ({key}); "
                             f"{flag} only sizes a set this script generates, so leave it out or use another --data")
