"""Symmetry transformations of an object model, following the BOP convention.

A BOP ``models_info.json`` entry may list discrete symmetries (flattened 4x4
matrices, translation in mm) and continuous ones (an ``axis`` and an
``offset`` point on it). Pose errors that are ambiguous under symmetry (MSSD,
MSPD) take the minimum over this list, so it must match the BOP toolkit's list
exactly, order included, for scores to agree.

The continuous symmetries are discretised so that the model vertex farthest
from the axis travels at most ``max_sym_disc_step`` x diameter between
consecutive rotations: ``ceil(pi / max_sym_disc_step)`` rotations over the full
circle (the farthest vertex is at most half a diameter from the axis).
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

__all__ = ["symmetries", "axis_angle_matrix", "nearest_symmetric"]


def axis_angle_matrix(angle: float, axis: Any) -> np.ndarray:
    """3x3 rotation by ``angle`` radians about ``axis`` (need not be unit), Rodrigues' formula."""
    a = np.asarray(axis, dtype=np.float64).reshape(3)
    norm = np.linalg.norm(a)
    if not np.isfinite(norm) or norm == 0.0:
        raise ValueError(f"symmetry axis must be a finite non-zero 3-vector, got {axis!r}")
    a = a / norm
    c, s = math.cos(angle), math.sin(angle)
    skew = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return c * np.eye(3) + (1.0 - c) * np.outer(a, a) + s * skew


def symmetries(model_info: Mapping[str, Any], max_sym_disc_step: float = 0.01) -> list[dict[str, np.ndarray]]:
    """All symmetry transformations of a model, as ``[{"R": 3x3, "t": 3x1 (mm)}, ...]``.

    The first entry is always the identity. Discrete symmetries follow in file
    order; when continuous symmetries are present, every discrete one
    (identity included) is composed with every discretised continuous rotation
    (continuous applied after discrete), and the rotations of several
    continuous axes are concatenated, as the BOP toolkit does.

    Args:
        model_info: one entry of ``models_info.json`` (keys
            ``symmetries_discrete`` and ``symmetries_continuous`` optional).
        max_sym_disc_step: largest step of the farthest vertex, as a fraction
            of the diameter, between consecutive discretised rotations.
    """
    if not max_sym_disc_step > 0:
        raise ValueError(f"max_sym_disc_step must be positive, got {max_sym_disc_step!r}")

    discrete = [{"R": np.eye(3), "t": np.zeros((3, 1))}]
    for i, sym in enumerate(model_info.get("symmetries_discrete", []) or []):
        m = np.asarray(sym, dtype=np.float64)
        if m.size != 16:
            raise ValueError(f"symmetries_discrete[{i}] must have 16 numbers (a 4x4 matrix), got {m.size}")
        m = m.reshape(4, 4)
        discrete.append({"R": m[:3, :3].copy(), "t": m[:3, 3].reshape(3, 1).copy()})

    continuous = []
    steps = int(math.ceil(math.pi / max_sym_disc_step))
    step = 2.0 * math.pi / steps
    for i, sym in enumerate(model_info.get("symmetries_continuous", []) or []):
        if "axis" not in sym or "offset" not in sym:
            raise ValueError(f"symmetries_continuous[{i}] needs 'axis' and 'offset', got keys {sorted(sym)}")
        offset = np.asarray(sym["offset"], dtype=np.float64).reshape(3, 1)
        for k in range(steps):
            R = axis_angle_matrix(k * step, sym["axis"])
            # Rotation about the axis through `offset`, not through the origin.
            continuous.append({"R": R, "t": offset - R @ offset})

    if not continuous:
        return discrete
    out = []
    for d in discrete:
        for c in continuous:
            out.append({"R": c["R"] @ d["R"], "t": c["R"] @ d["t"] + c["t"]})
    return out


def nearest_symmetric(pose: np.ndarray, reference: np.ndarray, symmetries: np.ndarray,
                      points: np.ndarray | None = None) -> np.ndarray:
    """The pose among ``pose @ S`` (S in ``symmetries``, (S, 4, 4), identity first) nearest ``reference``.

    All of them put the object's surface in the same place; the nearest keeps a sequence of poses
    continuous (a tracker's), so that ADD, which does not forgive symmetry, does not jump. Nearest
    is by the mean distance of ``points`` (N, 3) between the two poses, or by the rotation angle
    without points.
    """
    pose = np.asarray(pose, np.float64)
    syms = np.asarray(symmetries, np.float64).reshape(-1, 4, 4)
    if len(syms) <= 1:
        return pose
    candidates = pose @ syms  # (S, 4, 4)
    reference = np.asarray(reference, np.float64)
    if points is None:  # trace of R_ref^T R_c: larger is nearer
        cost = -np.einsum("ij,sij->s", reference[:3, :3], candidates[:, :3, :3])
    else:
        p = np.asarray(points, np.float64)
        moved = p @ candidates[:, :3, :3].transpose(0, 2, 1) + candidates[:, None, :3, 3]
        ref = p @ reference[:3, :3].T + reference[:3, 3]
        cost = np.linalg.norm(moved - ref, axis=-1).mean(-1)
    return candidates[int(np.argmin(cost))]
