"""Tracking metrics: ADD and ADD-S, the area under their accuracy curves up to 10 cm, and recovery.

The conventions of YCB-Video and YCBInEOAT, which pose trackers report:

* **ADD**: the mean distance between the model's points in the estimated and the true pose;
* **ADD-S**: the mean, over the points in the estimated pose, of the distance to the nearest point
  in the true pose (for symmetric objects, where the corresponding point is ill-defined);
* **ADD(-S)**: ADD for an object without symmetries, ADD-S for one with (the LineMOD / DenseFusion
  convention): where an object looks the same in several poses, ADD charges a tracker for
  picking a different one of them, which no image can tell apart;
* **AUC**: the area under the curve of the share of frames whose error is below a threshold, for
  thresholds from 0 to 10 cm, divided by 10 cm (in [0, 1]; papers print it x 100); that is the
  mean over frames of max(0, 10 cm - error) / 10 cm. The datasets' toolkits integrate the curve
  as VOC average precision, which credits each error's step from the error before it: at most
  1/n (n frames) more. A frame with no estimate (a lost track) counts as an error beyond any
  threshold.
* **frames to recover**: after an object comes back into view (it was less than 10% visible, or
  absent, in the frame before), how many frames pass until its estimate is right again (ADD-S
  below a tenth of its diameter); 0 when it is right in the first frame back.

A scene is a sequence: its frames are its images in image-id order. Distances are in metres.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

AUC_MAX_M = 0.1  # 10 cm
VISIBLE = 0.1  # visib_fract from which an object counts as in view
RECOVERED = 0.1  # ADD-S below this share of the diameter: the estimate is right


def add_error(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, pts: np.ndarray) -> float:
    """ADD: mean distance between the points ``pts`` (N, 3) in the two poses (same units as ``t``)."""
    pts = np.asarray(pts, np.float64)
    e = pts @ np.asarray(R_e, np.float64).T + np.reshape(t_e, 3)
    g = pts @ np.asarray(R_g, np.float64).T + np.reshape(t_g, 3)
    return float(np.linalg.norm(e - g, axis=1).mean())


def adds_error(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, pts: np.ndarray) -> float:
    """ADD-S: mean distance from each point in the estimated pose to the nearest point in the true one."""
    from scipy.spatial import cKDTree

    pts = np.asarray(pts, np.float64)
    e = pts @ np.asarray(R_e, np.float64).T + np.reshape(t_e, 3)
    g = pts @ np.asarray(R_g, np.float64).T + np.reshape(t_g, 3)
    return float(cKDTree(g).query(e, k=1)[0].mean())


def auc(errors: Sequence[float], max_error: float = AUC_MAX_M) -> float:
    """Area under the accuracy-threshold curve on [0, max_error], over max_error (see the module).

    ``errors``: one per frame; inf or nan (no estimate) is a failure. An empty list gives 0.
    """
    e = np.asarray(list(errors), np.float64)
    if not max_error > 0:
        raise ValueError(f"auc: max_error must be > 0, got {max_error!r}")
    n = len(e)
    if n == 0:
        return 0.0
    e = np.where(np.isfinite(e), e, np.inf)
    return float(np.mean(np.clip(1.0 - e / max_error, 0.0, 1.0)))


@dataclass
class TrackingScores:
    """What :func:`tracking_scores` measured."""

    auc_add: float  # every tracked object-frame of every sequence together
    auc_adds: float
    per_object: dict[int, dict[str, float]] = field(default_factory=dict)  # obj_id -> auc_add, auc_adds, frames
    recoveries: list[dict] = field(default_factory=list)  # one per return into view: scene, obj_id, im_id, frames
    frames: int = 0  # object-frames scored (ground-truth instances at least VISIBLE in view)
    missing: int = 0  # of them without an estimate
    auc_add_s: float = 0.0  # ADD(-S): ADD-S for the symmetric objects, ADD for the others
    symmetric: list[int] = field(default_factory=list)  # the obj_ids scored by ADD-S in ADD(-S)

    def to_json(self) -> dict[str, Any]:
        recovered = [r["frames"] for r in self.recoveries if r["frames"] is not None]
        return {"auc_add": self.auc_add, "auc_adds": self.auc_adds, "auc_add_s": self.auc_add_s,
                "symmetric": self.symmetric, "object_frames": self.frames,
                "missing": self.missing, "per_object": {str(k): v for k, v in self.per_object.items()},
                "returns": len(self.recoveries), "recovered": len(recovered),
                "frames_to_recover_max": max(recovered) if recovered else None,
                "frames_to_recover_median": float(np.median(recovered)) if recovered else None,
                "recoveries": self.recoveries}


def tracking_scores(dataset: Any, estimates: Sequence[Any], *, max_error: float = AUC_MAX_M) -> TrackingScores:
    """ADD / ADD-S AUC and recovery of ``estimates`` (``PoseEstimate``, metres) on a ``BopDataset``.

    Each ground-truth instance at least 10% visible is one object-frame; the estimate of its
    object in that image is matched to it (with several instances of one object, each estimate
    goes to the instance it is nearest, by ADD-S). Instances less visible than that are not
    scored, but mark the object out of view for the recovery count.
    """
    by_image: dict[tuple[int, int], dict[int, list]] = {}
    for e in estimates:
        by_image.setdefault((e.scene_id, e.im_id), {}).setdefault(e.obj_id, []).append(e)
    objects = dataset.load_objects(n_points=1000)
    add_all: list[float] = []
    adds_all: list[float] = []
    per_obj: dict[int, tuple[list, list]] = {}
    recoveries: list[dict] = []
    missing = 0
    for scene_id in sorted({k[0] for k in dataset.image_keys}):
        frames = sorted(im for s, im in dataset.image_keys if s == scene_id)
        in_view_before: dict[int, bool] = {}
        pending: dict[int, dict] = {}  # obj_id -> the return being counted
        for im_id in frames:
            image = dataset.image(scene_id, im_id)
            rows = by_image.get((scene_id, im_id), {})
            seen = set()
            for inst in image.instances:
                visible = inst.visib_fract is None or inst.visib_fract >= VISIBLE
                obj = objects[inst.obj_id]
                seen.add(inst.obj_id)
                if not visible:
                    in_view_before[inst.obj_id] = False
                    continue
                cands = rows.get(inst.obj_id, [])
                R_g, t_g = inst.pose[:3, :3], inst.pose[:3, 3]
                if cands:
                    errs = [adds_error(c.pose[:3, :3], c.pose[:3, 3], R_g, t_g, obj.points) for c in cands]
                    best = int(np.argmin(errs))
                    est = cands.pop(best)
                    e_adds = errs[best]
                    e_add = add_error(est.pose[:3, :3], est.pose[:3, 3], R_g, t_g, obj.points)
                else:
                    e_add = e_adds = float("inf")
                    missing += 1
                add_all.append(e_add)
                adds_all.append(e_adds)
                lists = per_obj.setdefault(inst.obj_id, ([], []))
                lists[0].append(e_add)
                lists[1].append(e_adds)
                right = e_adds < RECOVERED * float(obj.diameter)
                if in_view_before.get(inst.obj_id) is False:  # back in view: count until right
                    pending[inst.obj_id] = {"scene_id": scene_id, "obj_id": inst.obj_id, "im_id": im_id,
                                            "frames": None, "_count": 0}
                    recoveries.append(pending[inst.obj_id])
                if inst.obj_id in pending:
                    rec = pending[inst.obj_id]
                    if right:
                        rec["frames"] = rec.pop("_count")
                        del pending[inst.obj_id]
                    else:
                        rec["_count"] += 1
                in_view_before[inst.obj_id] = True
            for obj_id in set(in_view_before) - seen:  # not annotated in this frame: out of view
                in_view_before[obj_id] = False
        for rec in pending.values():  # never right again before the sequence ended
            rec.pop("_count", None)
    per_object = {o: {"auc_add": auc(a, max_error), "auc_adds": auc(s, max_error), "frames": len(a)}
                  for o, (a, s) in sorted(per_obj.items())}
    symmetric = sorted(o for o in per_obj if getattr(objects[o], "is_symmetric", False))
    add_s = [e for o, (a, s) in per_obj.items() for e in (s if o in symmetric else a)]
    return TrackingScores(auc(add_all, max_error), auc(adds_all, max_error), per_object, recoveries,
                          frames=len(add_all), missing=missing, auc_add_s=auc(add_s, max_error), symmetric=symmetric)
