"""Pose hypotheses with no initial pose: an SO(3) grid, reduced by symmetry, and a translation.

Rotation grid: a super-Fibonacci spiral (Alexa, "Super-Fibonacci Spirals: Fast, Low-Discrepancy
Sampling of SO(3)", CVPR 2022): N unit quaternions on two interleaved golden-ratio-like spirals,
near-uniform for any N. :func:`grid_spacing` states its covering radius: every rotation lies
within that angle of a grid rotation (checked by the tests on random rotations).

Translation (:func:`initial_translation`): the model's box centre is put on the ray through the
detection box's centre, at the depth where the diameter spans the box (the paper's ``t_bbox``),
or with depth at the median observed depth inside the mask plus the object's extent behind its
visible surface. :mod:`cir.estimate.scoring` then adjusts it per rotation.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

DEFAULT_HYPOTHESES = 600

# covering radius of the super-Fibonacci grid over the radius of N balls that would just cover
# SO(3) by volume (a lower bound for any grid): 1.40-1.57 measured for N = 20 .. 5000 (worst of
# 50k random rotations each); 1.75 leaves a margin (see tests/test_estimate_hypotheses.py)
_COVERING_FACTOR = 1.75

_PHI = math.sqrt(2.0)
_PSI = 1.533751168755204288118041


def fibonacci_quaternions(n: int) -> np.ndarray:
    """(n, 4) unit quaternions (w, x, y, z) of a super-Fibonacci spiral."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"number of rotation hypotheses must be an integer >= 1, got {n!r}")
    s = np.arange(n, dtype=np.float64) + 0.5
    r = np.sqrt(s / n)
    R = np.sqrt(1.0 - s / n)
    alpha = 2.0 * math.pi * s / _PHI
    beta = 2.0 * math.pi * s / _PSI
    return np.stack([r * np.sin(alpha), r * np.cos(alpha), R * np.sin(beta), R * np.cos(beta)], 1)


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices of (..., 4) quaternions (w, x, y, z), normalised first."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], -1).reshape(*q.shape[:-1], 3, 3)


def ball_radius(n: int) -> float:
    """Radius (radians) of n rotation balls whose volume equals SO(3)'s: the Haar measure of
    rotations within angle r of a point is (r - sin r) / pi."""
    target = math.pi / n
    lo, hi = 0.0, math.pi
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if mid - math.sin(mid) < target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def grid_spacing(n: int) -> float:
    """Stated covering radius (radians) of :func:`rotation_grid` with n rotations."""
    return min(math.pi, _COVERING_FACTOR * ball_radius(n))


def rotation_grid(n: int = DEFAULT_HYPOTHESES) -> np.ndarray:
    """(n, 3, 3) near-uniform rotations covering SO(3) within :func:`grid_spacing` (n)."""
    return quaternion_matrix(fibonacci_quaternions(n))


def rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle (radians) of Ra^T Rb, broadcasting over leading axes."""
    tr = np.einsum("...ij,...ij->...", np.asarray(Ra, np.float64), np.asarray(Rb, np.float64))
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def symmetry_rotations(obj: Any, step: float) -> np.ndarray:
    """(S, 3, 3) symmetry rotations of an object, continuous ones discretised at about ``step``
    radians (coarser than the evaluation's, enough to reduce a grid of that spacing).

    ``obj``: an :class:`cir.data.objects.ObjectModel` (its ``info`` is re-discretised when it
    lists continuous symmetries; otherwise its ``symmetries``), or an (S, 3|4, 3|4) array.
    """
    info = getattr(obj, "info", None) or {}
    if info.get("symmetries_continuous"):
        from ..geometry.symmetry import symmetries

        # ceil(pi / max_sym_disc_step) rotations per circle
        disc = math.pi / max(4, math.ceil(2 * math.pi / max(step, 1e-3)))
        return np.stack([s["R"] for s in symmetries(info, max_sym_disc_step=disc)])
    syms = getattr(obj, "symmetries", obj)
    syms = np.asarray(syms, dtype=np.float64)
    if syms.ndim != 3 or syms.shape[1:] not in ((3, 3), (4, 4)):
        raise ValueError(f"symmetries: expected (S, 3, 3) or (S, 4, 4), got {syms.shape}")
    return syms[:, :3, :3]


def reduce_by_symmetry(rotations: np.ndarray, syms: np.ndarray, tolerance: float) -> np.ndarray:
    """Indices of the rotations kept after dropping each one that lies within ``tolerance``
    radians of a kept rotation composed with a symmetry (R ~ R' S: both poses look the same).

    Greedy in grid order. Kept rotations cover SO(3) modulo the symmetries within the grid's
    spacing plus ``tolerance``.
    """
    R = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    S = np.asarray(syms, dtype=np.float64).reshape(-1, 3, 3)
    if len(S) <= 1:
        return np.arange(len(R))
    # R_i ~ R_j S_k  <=>  angle(R_j^T R_i, S_k) small  <=>  trace(S_k^T R_j^T R_i) large
    cos_tol = 1.0 + 2.0 * math.cos(tolerance)
    S_flat = S.reshape(len(S), 9)  # trace(S^T M) = sum(S * M)
    kept: list[int] = []
    kept_R = np.zeros((0, 3, 3))
    for i in range(len(R)):
        if kept:
            rel = np.einsum("kji,jl->kil", kept_R, R[i])  # R_j^T R_i for every kept j
            tr = rel.reshape(len(kept), 9) @ S_flat.T
            if tr.max() > cos_tol:
                continue
        kept.append(i)
        kept_R = R[kept]
    return np.asarray(kept, dtype=np.int64)


def model_centre(obj: Any) -> np.ndarray:
    """Centre of the object's axis-aligned bounding box, model frame, metres."""
    return np.asarray(obj.bbox_min, np.float64) + 0.5 * np.asarray(obj.bbox_size, np.float64)


def initial_translation(box_xyxy: Any, K: Any, obj: Any, depth: np.ndarray | None = None,
                        mask: np.ndarray | None = None) -> tuple[np.ndarray, str]:
    """Camera-frame position of the object's box centre for one detection, and how it was found.

    Without depth (or no valid depth in the mask): ``t_bbox``, the diameter spans the box's
    larger side (:func:`cir.data.translation_from_box`). With depth: the median valid depth in
    the mask (the box when there is no mask), plus the mean half-extent of the model (the
    centre lies behind the visible surface), on the ray through the box centre.
    Returns (3,) metres and ``"box"`` or ``"depth"``.
    """
    from ..data.crops import translation_from_box

    box = np.asarray(box_xyxy, np.float64).reshape(4)
    K = np.asarray(K, np.float64)
    t = translation_from_box(box, K, float(obj.diameter)).numpy()[0]
    how = "box"
    if depth is not None:
        H, W = depth.shape
        if mask is None:
            x1, y1 = max(0, int(math.floor(box[0] + 0.5))), max(0, int(math.floor(box[1] + 0.5)))
            x2, y2 = min(W, int(math.ceil(box[2] + 0.5))), min(H, int(math.ceil(box[3] + 0.5)))
            values = depth[y1:y2, x1:x2].reshape(-1)
        else:
            values = depth[mask]
        values = values[np.isfinite(values) & (values > 0)]
        if len(values) >= 3:
            z = float(np.median(values)) + 0.5 * float(np.mean(obj.bbox_size))
            uc, vc = 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3])
            t = np.array([(uc - K[0, 2]) / K[0, 0] * z, (vc - K[1, 2]) / K[1, 1] * z, z])
            how = "depth"
    return t, how
