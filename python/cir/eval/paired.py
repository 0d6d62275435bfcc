"""Whether one run's AR beats another's on the same targets: a paired bootstrap.

Held-out sets of a few dozen instances move by several hundredths of AR between two
checkpoints of one training run, so a difference of 0.03 on one set may be noise. Two runs
scored on the same targets pair up target by target (:meth:`cir.eval.Scores.per_target`);
resampling the targets with replacement, and both runs' shares of them together, gives an
interval for the difference that the targets' own spread sets.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = ["PairedDifference", "paired_difference"]

_KEY = ("scene_id", "im_id", "obj_id")


@dataclass(frozen=True)
class PairedDifference:
    """AR of run ``b`` minus run ``a`` on the same targets, with a bootstrap interval.

    Attributes:
        ar_a, ar_b: each run's AR (sum of ``found`` over sum of ``instances``).
        difference: ``ar_b - ar_a``.
        low, high: the central ``level`` interval of the difference over the resamples.
        b_better: the share of resamples where ``b`` scores higher than ``a``.
        targets: targets paired; ``instances``: instances to find in them.
    """

    ar_a: float
    ar_b: float
    difference: float
    low: float
    high: float
    level: float
    b_better: float
    targets: int
    instances: int
    resamples: int


def _table(rows: Sequence[Mapping[str, Any]], name: str) -> dict[tuple[int, int, int], tuple[int, float]]:
    out: dict[tuple[int, int, int], tuple[int, float]] = {}
    for i, r in enumerate(rows):
        missing = [k for k in (*_KEY, "instances", "found") if k not in r]
        if missing:
            raise ValueError(f"paired_difference: {name}[{i}] lacks {missing} (rows of Scores.per_target())")
        key = tuple(int(r[k]) for k in _KEY)
        n, found = int(r["instances"]), float(r["found"])
        if key in out:
            raise ValueError(f"paired_difference: {name} names target {key} (scene, image, object) twice")
        if n < 0 or not 0.0 <= found <= n:  # NaN fails the comparison too
            raise ValueError(f"paired_difference: {name}[{i}] (target {key}) has found={found} of {n} instances; "
                             "found must be in [0, instances]")
        out[key] = (n, found)
    return out


def paired_difference(a: Sequence[Mapping[str, Any]], b: Sequence[Mapping[str, Any]], *, resamples: int = 10000,
                      level: float = 0.95, seed: int = 0) -> PairedDifference:
    """Paired bootstrap of ``AR(b) - AR(a)`` over the targets both runs scored.

    ``a`` and ``b`` are :meth:`cir.eval.Scores.per_target` lists (or the ``targets`` of a
    ``benchmarks/bench_refine.py`` row). They must hold the same targets with the same
    instances to find: the same test set and split. ``seed`` fixes the resamples.
    """
    if not isinstance(resamples, int) or isinstance(resamples, bool) or resamples < 100:
        raise ValueError(f"paired_difference: resamples must be an int >= 100, got {resamples!r}")
    if not 0.5 <= level < 1.0:
        raise ValueError(f"paired_difference: level must be in [0.5, 1), got {level!r}")
    ta, tb = _table(a, "a"), _table(b, "b")
    if ta.keys() != tb.keys():
        only_a, only_b = sorted(ta.keys() - tb.keys()), sorted(tb.keys() - ta.keys())
        raise ValueError(f"paired_difference: the runs scored different targets ({len(only_a)} only in a, e.g. "
                         f"{only_a[:3]}; {len(only_b)} only in b, e.g. {only_b[:3]}): not the same test set")
    keys = sorted(ta)
    n = np.array([ta[k][0] for k in keys], dtype=np.float64)
    if any(ta[k][0] != tb[k][0] for k in keys):
        bad = [k for k in keys if ta[k][0] != tb[k][0]][:3]
        raise ValueError(f"paired_difference: targets {bad} have different instance counts in a and b")
    if not n.sum() > 0:
        raise ValueError("paired_difference: no instance to find in the targets")
    fa = np.array([ta[k][1] for k in keys])
    fb = np.array([tb[k][1] for k in keys])
    rng = np.random.default_rng(seed)
    diffs = np.empty(resamples)
    chunk = max(1, 2_000_000 // len(keys))
    for start in range(0, resamples, chunk):
        idx = rng.integers(0, len(keys), size=(min(chunk, resamples - start), len(keys)))
        total = n[idx].sum(axis=1)
        total[total == 0] = np.nan  # a resample of targets with nothing to find says nothing
        diffs[start:start + len(idx)] = (fb[idx].sum(axis=1) - fa[idx].sum(axis=1)) / total
    diffs = diffs[np.isfinite(diffs)]
    ar_a, ar_b = float(fa.sum() / n.sum()), float(fb.sum() / n.sum())
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(diffs, [tail, 1.0 - tail])
    return PairedDifference(ar_a, ar_b, ar_b - ar_a, float(low), float(high), level,
                            float(np.mean(diffs > 0)), len(keys), int(n.sum()), int(len(diffs)))
