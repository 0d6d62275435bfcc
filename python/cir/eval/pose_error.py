"""MSSD and MSPD, the symmetry-aware pose errors of the BOP challenge.

Drop-in for ``bop_toolkit_lib.pose_error.mssd`` / ``mspd``: same arguments,
same units (R 3x3, t 3x1 in mm, points in mm, errors in mm and pixels), same
results. The loop over symmetries is vectorised with numpy; many poses at once
are faster still with :mod:`cir.eval.batched`.

For a symmetry ``S = (R_s, t_s)`` the GT pose becomes ``(R_g R_s, R_g t_s + t_g)``
and the error is the smallest, over all symmetries, of the largest distance
between corresponding model points in the two poses.
"""
from __future__ import annotations

import warnings
from typing import Sequence

import numpy as np

from .validity import invalid_pose_reason, warn_invalid

__all__ = ["mssd", "mspd", "stack_symmetries", "project_points"]

# Symmetries are processed in chunks of at most this many (symmetry, point) pairs,
# so objects with thousands of symmetries and points stay within memory.
_CHUNK = 1 << 20


def stack_symmetries(syms: Sequence[dict]) -> tuple[np.ndarray, np.ndarray]:
    """``[{"R", "t"}, ...]`` -> (``(S, 3, 3)`` rotations, ``(S, 3)`` translations)."""
    if len(syms) == 0:
        raise ValueError("syms is empty: it must hold at least the identity")
    Rs = np.stack([np.asarray(s["R"], dtype=np.float64).reshape(3, 3) for s in syms])
    ts = np.stack([np.asarray(s["t"], dtype=np.float64).reshape(3) for s in syms])
    return Rs, ts


def project_points(pts: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Pixel coordinates ``(n, 2)`` of points ``(n, 3)`` seen in pose ``(R, t)`` by camera ``K``."""
    cam = pts @ (K @ R).T + (K @ np.reshape(t, (3, 1))).T
    return cam[:, :2] / cam[:, 2:3]


def _apply(R: np.ndarray, t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """``R p + t`` for rotations ``(S, 3, 3)``, translations ``(S, 3)``, points ``(P, 3)`` -> ``(S, P, 3)``.

    Written out element-wise so that equal poses give bit-identical points
    (a matmul may sum in a different order for different batch shapes), and
    identical poses thus an error of exactly 0.
    """
    x, y, z = pts[:, 0, None], pts[:, 1, None], pts[:, 2, None]
    return x * R[:, None, :, 0] + y * R[:, None, :, 1] + z * R[:, None, :, 2] + t[:, None, :]


def _gt_symmetric_poses(R_g, t_g, syms):
    """All GT poses equivalent under the symmetries: ``(S, 3, 3)`` and ``(S, 3)``."""
    Rs, ts = stack_symmetries(syms)
    R_g = np.asarray(R_g, dtype=np.float64).reshape(3, 3)
    t_g = np.asarray(t_g, dtype=np.float64).reshape(3)
    return R_g @ Rs, ts @ R_g.T + t_g


def _checked(name, R_e, t_e, R_g, t_g) -> bool:
    """True when both poses are usable; warns otherwise (the caller returns a miss)."""
    for which, R, t in (("estimate", R_e, t_e), ("ground truth", R_g, t_g)):
        reason = invalid_pose_reason(R, t)
        if reason is not None:
            warn_invalid(f"{name}: {which} pose", reason)
            return False
    return True


def _finite_or_inf(name: str, e: float) -> float:
    if np.isnan(e):
        warnings.warn(f"{name}: the error is NaN (points at depth 0?); counted as a miss", RuntimeWarning, stacklevel=3)
        return float("inf")
    return float(e)


def mssd(R_e, t_e, R_g, t_g, pts, syms) -> float:
    """Maximum Symmetry-aware Surface Distance in mm.

    Args:
        R_e, t_e: estimated rotation (3x3) and translation (3x1, mm).
        R_g, t_g: ground-truth rotation and translation.
        pts: ``(n, 3)`` model points in mm.
        syms: symmetry transformations, e.g. from :func:`cir.geometry.symmetry.symmetries`.

    Returns ``inf`` (with a warning) for a non-finite or non-orthonormal pose.
    """
    if not _checked("mssd", R_e, t_e, R_g, t_g):
        return float("inf")
    pts = np.asarray(pts, dtype=np.float64)
    R_gs, t_gs = _gt_symmetric_poses(R_g, t_g, syms)
    R_e = np.asarray(R_e, dtype=np.float64).reshape(1, 3, 3)
    t_e = np.asarray(t_e, dtype=np.float64).reshape(1, 3)
    pts_e = _apply(R_e, t_e, pts)[0]
    step = max(1, _CHUNK // max(1, len(pts)))
    best = np.inf
    for i in range(0, len(R_gs), step):
        pts_g = _apply(R_gs[i:i + step], t_gs[i:i + step], pts)
        best = min(best, np.linalg.norm(pts_e[None] - pts_g, axis=2).max(axis=1).min())
    return _finite_or_inf("mssd", best)


def mspd(R_e, t_e, R_g, t_g, K, pts, syms) -> float:
    """Maximum Symmetry-aware Projection Distance in pixels.

    Args as :func:`mssd`, plus ``K``, the 3x3 camera matrix. Returns ``inf``
    (with a warning) for a non-finite or non-orthonormal pose.
    """
    if not _checked("mspd", R_e, t_e, R_g, t_g):
        return float("inf")
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    pts = np.asarray(pts, dtype=np.float64)
    R_gs, t_gs = _gt_symmetric_poses(R_g, t_g, syms)
    R_e = np.asarray(R_e, dtype=np.float64).reshape(1, 3, 3)
    t_e = np.asarray(t_e, dtype=np.float64).reshape(1, 3)
    step = max(1, _CHUNK // max(1, len(pts)))
    best = np.inf
    with np.errstate(divide="ignore", invalid="ignore"):
        cam_e = _apply(K @ R_e, t_e @ K.T, pts)[0]
        uv_e = cam_e[:, :2] / cam_e[:, 2:3]
        for i in range(0, len(R_gs), step):
            cam = _apply(K @ R_gs[i:i + step], t_gs[i:i + step] @ K.T, pts)  # K [R|t] p of each GT-sym pose
            uv_g = cam[..., :2] / cam[..., 2:3]
            best = min(best, np.linalg.norm(uv_e[None] - uv_g, axis=2).max(axis=1).min())
    return _finite_or_inf("mspd", best)
