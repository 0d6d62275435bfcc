"""Which motions of an object its shape shows, and holding the others to a prior pose.

A small motion of an object, a twist (v, w) in its own frame about its centre c, moves a surface
point p by v + w x (p - c). Depth and silhouette see only the part along the surface normal n:
n . v + w . ((p - c) x n). Averaged over the surface, with the rotation scaled by the object's
radius so that both halves are in metres, these rows give a 6 x 6 information matrix, with
eigenvalues in [0, 1]. Its near-zero directions are motions the shape does not show: a solid of
revolution turning about its axis, or a sphere turning about any axis. Without texture, no image
shows them either, so a refiner's answer along them is noise. A tracker keeps its prediction
there (:func:`hold_unseen`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh


@dataclass(frozen=True)
class ShapeInformation:
    """What the shape of one object shows of its motion (module docstring)."""

    centre: np.ndarray  # (3,) metres, object frame: the twists' origin
    radius: float  # metres; twists are (v, radius * w) in `matrix`
    matrix: np.ndarray  # (6, 6) symmetric, eigenvalues in [0, 1]


def shape_information(mesh: trimesh.Trimesh, n_points: int = 4000, seed: int = 0) -> ShapeInformation:
    """The information matrix of ``mesh``'s surface (metres), from ``n_points`` area-uniform samples."""
    points, faces = trimesh.sample.sample_surface(mesh, n_points, seed=seed)
    normals = mesh.face_normals[faces]
    lo, hi = mesh.bounds
    centre = (lo + hi) / 2
    radius = float(np.linalg.norm(hi - lo) / 2) or 1.0
    rows = np.concatenate([normals, np.cross((points - centre) / radius, normals)], axis=1)
    return ShapeInformation(centre.astype(np.float64), radius, rows.T @ rows / len(rows))


def appearance_spread(mesh: trimesh.Trimesh, n_points: int = 2000, seed: int = 0) -> float:
    """Standard deviation of the surface colour (0-255, mean over R, G, B) at ``n_points`` samples:
    0 for a mesh of one colour or none."""
    if mesh.visual is None or mesh.visual.kind is None:
        return 0.0
    try:
        _, _, colours = trimesh.sample.sample_surface(mesh, n_points, sample_color=True, seed=seed)
    except Exception:  # a visual trimesh cannot sample (no image behind its UVs): no colour to go by
        return 0.0
    colours = np.asarray(colours, np.float64)
    if colours.ndim != 2 or colours.shape[1] < 3:
        return 0.0
    return float(colours[:, :3].std(0).mean())


def unseen_filter(info: ShapeInformation, tolerance: float) -> np.ndarray:
    """(6, 6) matrix that keeps a twist's shown directions and removes its unseen ones: along an
    eigenvector with eigenvalue e it scales by e^2 / (e^2 + tolerance^2)."""
    if not tolerance > 0:
        raise ValueError(f"unseen_filter: tolerance must be > 0, got {tolerance!r}")
    e, U = np.linalg.eigh(info.matrix)
    e = np.clip(e, 0.0, None)
    return (U * (e**2 / (e**2 + tolerance**2))) @ U.T


def hold_unseen(pose: np.ndarray, prior: np.ndarray, info: ShapeInformation, tolerance: float) -> np.ndarray:
    """``pose`` (4, 4, object-to-camera) with its motion from ``prior`` kept only along the directions
    the object's shape shows; along the others the pose stays at ``prior``."""
    import torch

    from .se3 import se3_exp, se3_log

    pose, prior = np.asarray(pose, np.float64), np.asarray(prior, np.float64)
    C = np.eye(4)
    C[:3, 3] = info.centre
    Cinv = np.eye(4)
    Cinv[:3, 3] = -info.centre
    motion = Cinv @ np.linalg.inv(prior) @ pose @ C  # object frame, about the centre
    xi = se3_log(torch.from_numpy(motion)).numpy()
    scale = np.array([1, 1, 1, info.radius, info.radius, info.radius])
    kept = unseen_filter(info, tolerance) @ (xi * scale) / scale
    return prior @ C @ se3_exp(torch.from_numpy(kept)).numpy() @ Cinv
