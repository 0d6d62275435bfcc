"""Per-instance pose errors of a refinement run, and their summary by visibility.

BOP recall says how many targets were found; these say which: each instance's
rotation (degrees) and translation (mm) error before and after, with its visible
fraction, so that a loss can be traced to occluded or to whole objects.
Symmetric objects are compared through the symmetry nearest the ground truth.
"""
from __future__ import annotations

import numpy as np

from cir.geometry.symmetry import nearest_symmetric

# Visible-fraction buckets, [low, high); and what counts as a good pose in them.
VISIBILITY_BUCKETS = ((0.0, 0.5), (0.5, 0.9), (0.9, 1.01))
GOOD_DEG, GOOD_MM = 5.0, 10.0


def pose_error(pose: np.ndarray, gt: np.ndarray, symmetries: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error in mm) of ``pose`` against ``gt``, up to symmetry."""
    P = nearest_symmetric(np.asarray(pose, np.float64), gt, symmetries)
    cos = (np.trace(P[:3, :3].T @ gt[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))), float(np.linalg.norm(P[:3, 3] - gt[:3, 3]) * 1000)


def instance_errors(dataset, initial: list, refined: list, objects) -> list[dict]:
    """One dict per initial estimate that was refined: its instance, visible fraction and errors.

    ``initial`` is ``perturbed_ground_truth(dataset)`` with its defaults (every instance of the
    target images, in dataset order) and ``refined`` what ``refine_estimates`` made of it.
    Images where rows were skipped are left out, since their rows no longer pair up.
    """
    by_image: dict[tuple[int, int], list] = {}
    for e in refined:
        by_image.setdefault((e.scene_id, e.im_id), []).append(e)
    starts: dict[tuple[int, int], list] = {}
    for e in initial:
        starts.setdefault((e.scene_id, e.im_id), []).append(e)
    out = []
    for key, inits in starts.items():
        done = by_image.get(key, [])
        instances = dataset.image(*key).instances
        if len(done) != len(inits) or len(instances) != len(inits):
            continue
        for inst, e0, e1 in zip(instances, inits, done):
            if not inst.obj_id == e0.obj_id == e1.obj_id:
                raise ValueError(f"scene {key[0]} image {key[1]}: estimates and instances are not in the same "
                                 f"order (obj_id {inst.obj_id}, {e0.obj_id}, {e1.obj_id})")
            syms = objects[inst.obj_id].symmetries
            gt = np.asarray(inst.pose, np.float64)
            (r0, t0), (r1, t1) = pose_error(e0.pose, gt, syms), pose_error(e1.pose, gt, syms)
            out.append({"scene_id": key[0], "im_id": key[1], "obj_id": inst.obj_id,
                        "visib_fract": inst.visib_fract, "rot_deg_before": r0, "trans_mm_before": t0,
                        "rot_deg_after": r1, "trans_mm_after": t1})
    return out


def by_visibility(instances: list[dict]) -> dict[str, dict]:
    """Per visible-fraction bucket: instances, and the share within GOOD_DEG and GOOD_MM before and after."""
    out = {}
    for lo, hi in VISIBILITY_BUCKETS:
        rows = [r for r in instances if r["visib_fract"] is not None and lo <= r["visib_fract"] < hi]
        good = lambda w: float(np.mean([r[f"rot_deg_{w}"] < GOOD_DEG and r[f"trans_mm_{w}"] < GOOD_MM  # noqa: E731
                                        for r in rows])) if rows else None
        out[f"{lo:g}-{min(hi, 1.0):g}"] = {"instances": len(rows), "good_before": good("before"),
                                           "good_after": good("after")}
    return out
