"""Which estimates and which GT instances take part in BOP19 scoring.

* A target is ``(scene_id, im_id, obj_id, inst_count)``: find ``inst_count``
  instances of the object in the image (``test_targets_bop19.json``).
* Only the ``inst_count`` highest-scoring estimates of a target are scored.
* With ``visib_gt_min < 0`` (the BOP19 setting) the ``inst_count`` most visible
  GT instances of each target object are the ones to find; with
  ``visib_gt_min >= 0`` every GT instance of a target object with
  ``visib_fract >= visib_gt_min``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

__all__ = ["Target", "targets_from_gt", "valid_gt_mask", "top_estimates", "DEFAULT_MIN_VISIB"]

# Without a targets file, GT instances at least this visible are the targets (BOP's own rule).
DEFAULT_MIN_VISIB = 0.1


@dataclass(frozen=True)
class Target:
    """Find ``inst_count`` instances of ``obj_id`` in image ``(scene_id, im_id)``."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


def targets_from_gt(images: Iterable[tuple[int, int, Sequence[int], Sequence[float]]],
                    min_visib_fract: float = DEFAULT_MIN_VISIB) -> list[Target]:
    """Targets made from GT annotations when no targets file exists.

    Args:
        images: ``(scene_id, im_id, obj_ids, visib_fracts)`` per image, one
            entry of each list per GT instance.
        min_visib_fract: instances less visible than this are not targets.
    """
    out = []
    for scene_id, im_id, obj_ids, visib in images:
        counts: dict[int, int] = {}
        for obj_id, v in zip(obj_ids, visib):
            if v >= min_visib_fract:
                counts[int(obj_id)] = counts.get(int(obj_id), 0) + 1
        out.extend(Target(int(scene_id), int(im_id), o, c) for o, c in sorted(counts.items()))
    return out


def valid_gt_mask(obj_ids: Sequence[int], visib_fracts: Sequence[float], inst_counts: dict[int, int],
                  visib_gt_min: float = -1.0) -> np.ndarray:
    """Which GT instances of one image are to be found.

    Args:
        obj_ids, visib_fracts: per GT instance of the image, in scene_gt order.
        inst_counts: ``{obj_id: inst_count}`` of the image's targets.
        visib_gt_min: see the module docstring.
    """
    n = len(obj_ids)
    if visib_gt_min >= 0:
        return np.array([obj_ids[i] in inst_counts and visib_fracts[i] >= visib_gt_min for i in range(n)], dtype=bool)
    valid = np.zeros(n, dtype=bool)
    left = dict(inst_counts)
    # Most visible first; sorted() is stable, so equal visibility keeps scene_gt order.
    for i in sorted(range(n), key=lambda i: visib_fracts[i], reverse=True):
        if left.get(obj_ids[i], 0) > 0:
            valid[i] = True
            left[obj_ids[i]] -= 1
    return valid


def top_estimates(scores: Sequence[float], count: int) -> list[int]:
    """Indices of the ``count`` highest scores, best first; ties keep input order."""
    return sorted(range(len(scores)), key=lambda i: scores[i], reverse=True)[:max(0, count)]
