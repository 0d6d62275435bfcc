"""Recall and average recall (AR) from per-target errors, BOP19 rules.

Recall pools all instances: true positives over GT instances to be found,
summed over every image and object. AR of a metric is the mean recall over
its thresholds (and, for VSD, its taus); the BOP19 AR is the mean over metrics.
Per-object recalls use the same counts restricted to one object.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .matching import match_counts
from .settings import EvalSettings

__all__ = ["TargetErrors", "RecallTable", "recall_tables"]


@dataclass
class TargetErrors:
    """The scored estimates of one target object in one image.

    Attributes:
        valid: ``(G,)`` which of the image's GT instances of the object are to be found.
        errors: ``{metric: (E, G, T)}`` normalised errors (MSSD / diameter,
            MSPD x 640 / width, VSD per tau) of the E scored estimates, in
            decreasing score order.
    """

    scene_id: int
    im_id: int
    obj_id: int
    valid: np.ndarray
    errors: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class RecallTable:
    """Recalls of one metric: rows are taus (one row but for VSD), columns thresholds."""

    metric: str
    thresholds: tuple[float, ...]
    recall: np.ndarray  # (T, H)
    targets: int
    obj_recall: dict[int, np.ndarray]  # (T, H) per object with at least one instance to find
    obj_targets: dict[int, int]
    # (scene_id, im_id, obj_id) -> true positives (T, H) and instances to find: what pairs two runs
    target_tp: dict[tuple[int, int, int], np.ndarray] = field(default_factory=dict)
    target_n: dict[tuple[int, int, int], int] = field(default_factory=dict)

    @property
    def average_recall(self) -> float:
        return float(self.recall.mean())

    def obj_average_recall(self, obj_id: int) -> float:
        return float(self.obj_recall[obj_id].mean())


def recall_tables(groups: list[TargetErrors], settings: EvalSettings) -> dict[str, RecallTable]:
    """One :class:`RecallTable` per metric of ``settings``."""
    out = {}
    for metric in settings.metrics:
        ths = np.asarray(settings.thresholds(metric), dtype=np.float64)
        T = settings.settings_count(metric)
        tp = np.zeros((T, len(ths)), dtype=np.int64)
        obj_tp: dict[int, np.ndarray] = {}
        obj_n: dict[int, int] = {}
        target_tp: dict[tuple[int, int, int], np.ndarray] = {}
        target_n: dict[tuple[int, int, int], int] = {}
        for g in groups:
            n_valid = int(np.count_nonzero(g.valid))
            errs = g.errors.get(metric)
            if errs is None:
                errs = np.zeros((0, len(g.valid), T))
            if errs.shape[1:] != (len(g.valid), T):
                raise ValueError(f"{metric} errors of scene {g.scene_id}, image {g.im_id}, object {g.obj_id} "
                                 f"have shape {errs.shape}, expected (E, {len(g.valid)}, {T})")
            counts = match_counts(errs, g.valid, ths)
            tp += counts
            obj_tp[g.obj_id] = obj_tp.get(g.obj_id, 0) + counts
            obj_n[g.obj_id] = obj_n.get(g.obj_id, 0) + n_valid
            key = (g.scene_id, g.im_id, g.obj_id)
            target_tp[key] = target_tp.get(key, 0) + counts
            target_n[key] = target_n.get(key, 0) + n_valid
        total = sum(obj_n.values())
        recall = tp / total if total else np.zeros_like(tp, dtype=np.float64)
        obj_recall = {o: obj_tp[o] / n for o, n in sorted(obj_n.items()) if n > 0}
        out[metric] = RecallTable(metric, tuple(ths.tolist()), recall.astype(np.float64), total,
                                  obj_recall, {o: n for o, n in sorted(obj_n.items()) if n > 0},
                                  target_tp, target_n)
    return out
