"""BOP19 scores of pose estimates: errors, matching, recall, average recall.

``score_results(dataset_root, "method_ds-test.csv")`` does what the BOP
toolkit's ``eval_bop19_pose.py`` does, in one process:

1. the results CSV is read (t in mm) and timings are checked: every estimate
   of an image must report the same time;
2. the targets come from ``test_targets_bop19.json``, or, without it, every GT
   instance with ``visib_fract >= 0.1``; only the ``inst_count`` best-scoring
   estimates of a target are scored (see :mod:`cir.eval.targets`);
3. each scored estimate gets VSD, MSSD and MSPD against every GT instance of
   its object in the image, with the toolkit's shortcuts: MSSD is infinite when
   the centres are a diameter or more apart, VSD is 1 when the projected
   bounding spheres don't overlap;
4. estimates are matched greedily and recalls pooled over all instances
   (:mod:`cir.eval.recall`).

Estimates with NaN or non-orthonormal rotations are misses, with a warning.
"""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np

from .recall import RecallTable, TargetErrors, recall_tables
from .settings import EvalSettings
from .targets import Target, targets_from_gt, top_estimates, valid_gt_mask
from .validity import describe_estimate

__all__ = ["Scores", "score_results", "score_estimates", "average_time_per_image", "default_models_folder"]


@dataclass
class Scores:
    """Result of an evaluation.

    Attributes:
        average_recall: BOP19 AR, the mean of the metrics' ARs.
        tables: per metric, recall for every (tau, threshold) and per object.
        average_time_per_image: mean of the per-image times in seconds, -1 when unknown.
        estimates_scored: how many estimates took part (the top ones of each target).
        skipped: what was left out and why: rows naming an image the split lacks, images whose
            VSD could not be computed (their estimates count as misses).
    """

    average_recall: float
    tables: dict[str, RecallTable]
    average_time_per_image: float
    estimates_scored: int
    skipped: list[str] = field(default_factory=list)  # rows and images left out, each with its reason

    def average_recall_of(self, metric: str) -> float:
        return self.tables[metric].average_recall

    @property
    def targets_count(self) -> int:
        return next(iter(self.tables.values())).targets

    def per_object(self) -> dict[int, dict[str, float]]:
        """``{obj_id: {"vsd": AR, "mssd": AR, "mspd": AR, "average": mean}}`` over objects with targets."""
        out: dict[int, dict[str, float]] = {}
        for metric, table in self.tables.items():
            for obj_id in table.obj_recall:
                out.setdefault(obj_id, {})[metric] = table.obj_average_recall(obj_id)
        for obj_id, ars in out.items():
            ars["average"] = float(np.mean([ars[m] for m in self.tables]))
        return dict(sorted(out.items()))

    def per_target(self) -> list[dict[str, Any]]:
        """Each target's share of the AR: ``instances`` to find and ``found``, the instances found
        averaged over every metric's thresholds, so that AR = sum(found) / sum(instances).

        Two runs on the same targets pair up by ``(scene_id, im_id, obj_id)``
        (:func:`cir.eval.paired.paired_difference`)."""
        first = next(iter(self.tables.values()))
        out = []
        for key, n in first.target_n.items():
            found = float(np.mean([t.target_tp[key].mean() for t in self.tables.values()]))
            out.append({"scene_id": key[0], "im_id": key[1], "obj_id": key[2], "instances": n, "found": found})
        return out

    def to_json(self) -> dict[str, Any]:
        """Keys of the toolkit's ``scores_bop19.json``, plus per-object recalls and the recall curves."""
        out: dict[str, Any] = {f"bop19_average_recall_{m}": t.average_recall for m, t in self.tables.items()}
        out["bop19_average_recall"] = self.average_recall
        out["bop19_average_time_per_image"] = self.average_time_per_image
        out["per_object_average_recall"] = {str(k): v for k, v in self.per_object().items()}
        out["metrics"] = list(self.tables)  # bop19_average_recall is the mean over these
        out["targets_count"] = self.targets_count
        out["estimates_scored"] = self.estimates_scored
        out["skipped"] = list(self.skipped)
        out["recall_curves"] = {m: {"thresholds": list(t.thresholds), "recall": t.recall.tolist()}
                                for m, t in self.tables.items()}
        return out


def average_time_per_image(estimates: Iterable[Any]) -> float:
    """Mean of the per-image run times; -1 if any estimate has no time (< 0).

    Raises ``ValueError`` when two estimates of one image report times more
    than 1 ms apart, as the toolkit does.
    """
    times: dict[tuple[int, int], tuple[float, Any]] = {}
    available = True
    for i, e in enumerate(estimates):
        if not e.time >= 0:  # also catches NaN
            available = False
            continue
        key = (e.scene_id, e.im_id)
        if key in times:
            first, where = times[key]
            if abs(first - e.time) > 0.001:
                raise ValueError(f"scene {key[0]}, image {key[1]}: estimates report different times "
                                 f"({first} at {where}, {e.time} at {describe_estimate(e, i)}); all estimates of an image "
                                 "must carry the time spent on the whole image")
        else:
            times[key] = (e.time, describe_estimate(e, i))
    if not available or not times:
        return -1.0
    return float(np.mean([t for t, _ in times.values()]))


def default_models_folder(root: str | os.PathLike) -> str:
    """``models_eval`` when the dataset has it (the toolkit evaluates on those), else ``models``."""
    return "models_eval" if os.path.isdir(os.path.join(os.fspath(root), "models_eval")) else "models"


def score_results(
    dataset_root: str | os.PathLike,
    results_path: str | os.PathLike,
    split: str = "test",
    *,
    settings: EvalSettings | None = None,
    models: str | None = None,
    progress: bool = False,
    device: Any = None,
) -> Scores:
    """Score a BOP results CSV against a BOP dataset split.

    Args:
        dataset_root: the dataset folder (``camera.json``, ``models*/``, split folders).
        results_path: the CSV (``scene_id,im_id,obj_id,score,R,t,time``, t in mm).
        split: the split folder.
        settings: thresholds and tolerances (BOP19 defaults).
        models: models folder (default: ``models_eval`` if present, else ``models``).
        progress: show a progress bar.
        device: torch device for MSSD / MSPD (default CPU).
    """
    from cir.data.bop import BopDataset
    from cir.data.results import read_results

    estimates = read_results(results_path, allow_empty=True)  # no rows: every target is a miss
    dataset = BopDataset(dataset_root, split, models=models or default_models_folder(dataset_root))
    return score_estimates(dataset, estimates, settings=settings, progress=progress, device=device)


def score_estimates(
    dataset: Any,
    estimates: list[Any],
    *,
    settings: EvalSettings | None = None,
    progress: bool = False,
    device: Any = None,
    renderer: Any = None,
) -> Scores:
    """Score in-memory estimates (``cir.data.results.PoseEstimate``, poses in metres).

    Args:
        dataset: a ``cir.data.bop.BopDataset``.
        renderer: for VSD, anything with ``render_object`` (mm); by default a
            :class:`cir.eval.render_adapter.DepthRenderer` of the dataset's models.
    """
    from .errors_table import compute_errors  # the heavy part, torch and rendering

    settings = settings or EvalSettings()
    avg_time = average_time_per_image(estimates)
    models_info = dataset.models_info
    for i, e in enumerate(estimates):
        if e.obj_id not in models_info:
            raise ValueError(f"{describe_estimate(e, i)}: obj_id {e.obj_id} is not an object of the dataset "
                             f"(models_info.json has {sorted(models_info)})")

    skipped = _unknown_images(dataset, estimates)
    targets = _targets(dataset)
    by_target: dict[tuple[int, int, int], list[int]] = {}
    for i, e in enumerate(estimates):
        by_target.setdefault((e.scene_id, e.im_id, e.obj_id), []).append(i)

    images: dict[tuple[int, int], dict[int, int]] = {}
    for t in targets:
        images.setdefault((t.scene_id, t.im_id), {})[t.obj_id] = t.inst_count

    jobs = []  # (image, [(obj_id, valid mask, gt ids, scored estimate indices)])
    for (scene_id, im_id), inst_counts in images.items():
        image = dataset.image(scene_id, im_id)
        gt_objs = [inst.obj_id for inst in image.instances]
        visib = [_visib(inst, scene_id, im_id) for inst in image.instances]
        valid = valid_gt_mask(gt_objs, visib, inst_counts, settings.visib_gt_min)
        groups = []
        for obj_id, count in inst_counts.items():
            idx = by_target.get((scene_id, im_id, obj_id), [])
            scores = [_score(estimates[i], i) for i in idx]
            chosen = [idx[k] for k in top_estimates(scores, count)]
            gt_ids = [g for g, o in enumerate(gt_objs) if o == obj_id]
            groups.append((obj_id, valid[gt_ids], gt_ids, chosen))
        jobs.append((image, groups))

    errors = compute_errors(dataset, estimates, jobs, settings, progress=progress, device=device, renderer=renderer,
                            skipped=skipped)
    target_errors = [
        TargetErrors(image.scene_id, image.im_id, obj_id, valid, errors[(image.scene_id, image.im_id, obj_id)])
        for image, groups in jobs for obj_id, valid, _, _ in groups
    ]
    tables = recall_tables(target_errors, settings)
    n_scored = sum(len(chosen) for _, groups in jobs for *_, chosen in groups)
    ar = float(np.mean([t.average_recall for t in tables.values()]))
    return Scores(ar, tables, avg_time, n_scored, skipped)


def _unknown_images(dataset: Any, estimates: list[Any]) -> list[str]:
    """One message per row whose scene / image is not in the split (such rows score nothing)."""
    keys = set(dataset.image_keys)
    return [f"{describe_estimate(e, i)}: scene {e.scene_id} image {e.im_id} is not in {dataset.split_path}; "
            "row not scored" for i, e in enumerate(estimates) if (e.scene_id, e.im_id) not in keys]


def _targets(dataset: Any) -> list[Target]:
    raw = dataset.targets
    if raw is not None:
        known = set(dataset.scene_ids)
        out = []
        for i, t in enumerate(raw):
            target = Target(int(t["scene_id"]), int(t["im_id"]), int(t["obj_id"]), int(t["inst_count"]))
            if target.scene_id not in known:
                raise ValueError(f"test_targets_bop19.json entry {i}: scene {target.scene_id} is not in "
                                 f"split {dataset.split!r} (has {dataset.scene_ids})")
            out.append(target)
        return out
    annotated = []
    for image in dataset.images():
        objs = [inst.obj_id for inst in image.instances]
        annotated.append((image.scene_id, image.im_id, objs,
                          [_visib(inst, image.scene_id, image.im_id) for inst in image.instances]))
    return targets_from_gt(annotated)


def _visib(inst: Any, scene_id: int, im_id: int) -> float:
    v = inst.visib_fract
    if v is None:
        raise ValueError(f"scene {scene_id}, image {im_id}, instance {inst.gt_id}: no visib_fract in "
                         "scene_gt_info.json; scoring needs it to know which instances are targets")
    return float(v)


def _score(e: Any, i: int) -> float:
    if np.isnan(e.score):
        warnings.warn(f"{describe_estimate(e, i)}: score is NaN; ranked last", RuntimeWarning, stacklevel=3)
        return -np.inf
    return float(e.score)
