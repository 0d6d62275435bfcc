"""Which estimated poses can be scored at all.

A results file may hold NaN, infinite or non-orthonormal rotations (a
regressor's raw output, a truncated print). Such a pose is counted as a miss
with a warning, never a crash and never a silent NaN. The tolerance is loose on
purpose: BOP results are printed with a few decimals, and the toolkit scores
those as they are.
"""
from __future__ import annotations

import warnings

import numpy as np

__all__ = ["ORTHONORMAL_TOL", "invalid_pose_reason", "warn_invalid", "describe_estimate"]

# Largest |R^T R - I| entry accepted as a rotation.
ORTHONORMAL_TOL = 1e-2


def invalid_pose_reason(R, t, tol: float = ORTHONORMAL_TOL) -> str | None:
    """Why ``(R, t)`` is not a usable pose, or ``None`` when it is.

    ``R`` must be a finite 3x3 rotation (orthonormal within ``tol``, det > 0),
    ``t`` a finite 3-vector.
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.shape != (3, 3):
        return f"R has shape {R.shape}, expected (3, 3)"
    if t.size != 3:
        return f"t has {t.size} elements, expected 3"
    if not np.all(np.isfinite(R)):
        return "R is not finite"
    if not np.all(np.isfinite(t)):
        return "t is not finite"
    dev = float(np.abs(R.T @ R - np.eye(3)).max())
    if dev > tol:
        return f"R is not orthonormal (max |R^T R - I| = {dev:.3g} > {tol:g})"
    if np.linalg.det(R) <= 0:
        return "R is a reflection (det <= 0)"
    return None


def warn_invalid(where: str, reason: str) -> None:
    """Warn that a pose is counted as a miss."""
    warnings.warn(f"{where}: {reason}; counted as a miss", RuntimeWarning, stacklevel=3)


def describe_estimate(e, index: int) -> str:
    """Where an estimate came from, for messages: its CSV line when known."""
    line = getattr(e, "line", None)
    if line is not None:
        return f"results line {line}"
    return f"estimate {index} (scene {e.scene_id}, image {e.im_id}, object {e.obj_id})"
