"""Visible Surface Discrepancy (VSD), BOP19 variant.

Drop-in for ``bop_toolkit_lib.pose_error.vsd``. The rule, per pixel:

* Depth maps become distance maps: distance from the camera centre, not z.
* GT visibility: the GT rendering has depth there and either the test depth is
  missing (0 counts as visible, so shiny objects are not punished) or the
  rendered distance is at most ``delta`` mm behind the test distance.
* Estimate visibility: the same test for the estimate's rendering, plus every
  GT-visible pixel where the estimate has depth.
* On the intersection a pixel costs 1 when ``|dist_gt - dist_est| >= tau``
  (``cost_type="step"``; ``"tlinear"`` costs ``min(1, |.| / tau)``); every pixel
  of the union outside the intersection costs 1. VSD is the mean cost over the
  union, 1 for an empty union.

Differences of distances in the visibility test are taken in float32, as the
toolkit does, so that pixels on the ``delta`` border fall on the same side.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .validity import invalid_pose_reason, warn_invalid

__all__ = [
    "vsd",
    "vsd_from_depths",
    "depth_to_distance",
    "visible_mask_gt",
    "visible_mask_est",
    "sphere_projections_overlap",
]


def depth_to_distance(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Distance from the camera centre of the point seen at each pixel (0 where depth is 0)."""
    h, w = depth.shape
    xs = (np.arange(w) - K[0, 2]) / np.float64(K[0, 0])
    ys = (np.arange(h) - K[1, 2]) / np.float64(K[1, 1])
    X = xs[None, :] * depth
    Y = ys[:, None] * depth
    return np.sqrt(X ** 2 + Y ** 2 + depth.astype(np.float64) ** 2)


def _visible(dist_test: np.ndarray, dist_model: np.ndarray, delta: float) -> np.ndarray:
    if dist_test.shape != dist_model.shape:
        raise ValueError(f"test depth has shape {dist_test.shape} but the rendering has {dist_model.shape}")
    behind = dist_model.astype(np.float32) - dist_test.astype(np.float32)
    return ((behind <= delta) | (dist_test == 0)) & (dist_model > 0)


def visible_mask_gt(dist_test: np.ndarray, dist_gt: np.ndarray, delta: float) -> np.ndarray:
    """Pixels where the object in the GT pose is visible (BOP19 rule)."""
    return _visible(dist_test, dist_gt, delta)


def visible_mask_est(dist_test: np.ndarray, dist_est: np.ndarray, visib_gt: np.ndarray, delta: float) -> np.ndarray:
    """Pixels where the object in the estimated pose counts as visible.

    The GT-visible region is added where the estimate has depth: an estimate
    that is right must not be punished for occluders it would be hidden by.
    """
    return _visible(dist_test, dist_est, delta) | (visib_gt & (dist_est > 0))


def vsd_from_depths(
    depth_est: np.ndarray,
    depth_gt: np.ndarray,
    depth_test: np.ndarray,
    K: np.ndarray,
    delta: float,
    taus: Sequence[float],
    normalized_by_diameter: bool,
    diameter: float,
    cost_type: str = "step",
) -> list[float]:
    """VSD, one value per ``tau``, from depth maps (mm) already rendered."""
    if cost_type not in ("step", "tlinear"):
        raise ValueError(f"cost_type must be 'step' or 'tlinear', got {cost_type!r}")
    K = np.asarray(K, dtype=np.float64)
    dist_test = depth_to_distance(depth_test, K)
    dist_gt = depth_to_distance(depth_gt, K)
    dist_est = depth_to_distance(depth_est, K)
    visib_gt = visible_mask_gt(dist_test, dist_gt, delta)
    visib_est = visible_mask_est(dist_test, dist_est, visib_gt, delta)

    inter = visib_gt & visib_est
    union_count = int(np.count_nonzero(visib_gt | visib_est))
    if union_count == 0:
        return [1.0] * len(taus)
    outside_count = union_count - int(np.count_nonzero(inter))
    dists = np.abs(dist_gt[inter] - dist_est[inter])
    if normalized_by_diameter:
        dists = dists / diameter

    errors = []
    for tau in taus:
        if cost_type == "step":
            cost = float(np.count_nonzero(dists >= tau))
        else:
            cost = float(np.minimum(dists / tau, 1.0).sum())
        errors.append((cost + outside_count) / float(union_count))
    return errors


def vsd(
    R_e,
    t_e,
    R_g,
    t_g,
    depth_test,
    K,
    delta,
    taus,
    normalized_by_diameter,
    diameter,
    renderer,
    obj_id,
    cost_type: str = "step",
) -> list[float]:
    """Visible Surface Discrepancy for each misalignment tolerance in ``taus``.

    ``renderer.render_object(obj_id, R, t, fx, fy, cx, cy)`` must return
    ``{"depth": h x w depth map in mm}``, 0 where the object is absent
    (:class:`cir.eval.render_adapter.DepthRenderer` is one). ``delta`` and
    ``t`` are in mm; with ``normalized_by_diameter`` the taus are fractions of
    ``diameter``. A non-finite or non-orthonormal pose gives 1 for every tau,
    with a warning.
    """
    for which, R, t in (("estimate", R_e, t_e), ("ground truth", R_g, t_g)):
        reason = invalid_pose_reason(R, t)
        if reason is not None:
            warn_invalid(f"vsd: {which} pose", reason)
            return [1.0] * len(taus)
    K = np.asarray(K, dtype=np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    depth_est = renderer.render_object(obj_id, R_e, t_e, fx, fy, cx, cy)["depth"]
    depth_gt = renderer.render_object(obj_id, R_g, t_g, fx, fy, cx, cy)["depth"]
    return vsd_from_depths(depth_est, depth_gt, depth_test, K, delta, taus, normalized_by_diameter, diameter, cost_type)


def sphere_projections_overlap(radius: float, t_a, t_b) -> bool:
    """Whether the image discs of two bounding spheres (centres ``t_a``, ``t_b``) overlap.

    The toolkit's approximation, used to skip rendering: VSD is 1 when they
    don't. A centre at depth 0 counts as no overlap.
    """
    a = np.asarray(t_a, dtype=np.float64).reshape(3)
    b = np.asarray(t_b, dtype=np.float64).reshape(3)
    if a[2] == 0 or b[2] == 0:
        return False
    gap = np.linalg.norm((a / a[2])[:2] - (b / b[2])[:2])
    return bool(gap < radius * (1.0 / a[2] + 1.0 / b[2]))
