"""A tiny synthetic BOP dataset and a tiny-crop small network for the cir.train tests."""
from __future__ import annotations

from dataclasses import replace

from cir.model import NetworkConfig

CROP = dict(crop_width=96, crop_height=64)  # a 16 x 24 grid: the small preset's 4 pyramid levels still fit
TINY_SMALL = replace(NetworkConfig.small(), **CROP)


def make_dataset(root, split="train", images=2, first_obj_id=1, seed=0):
    from cir.data.synth import generate

    generate(root, scenes=1, images=images, width=160, height=120, num_procedural=2, objects_per_image=(1, 2),
             split=split, seed=seed, first_obj_id=first_obj_id, progress=False)
    return root
