"""The paper's pose perturbation: Euler angles with std 15 deg, translation std (1, 1, 5) cm."""
from __future__ import annotations

import numpy as np

EULER_STD_DEG = 15.0
TRANSLATION_STD_M = (0.01, 0.01, 0.05)


def euler_matrix(angles: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation Rz @ Ry @ Rx of xyz Euler angles (..., 3), radians."""
    a = np.asarray(angles, dtype=np.float64)
    cx, cy, cz = np.cos(a[..., 0]), np.cos(a[..., 1]), np.cos(a[..., 2])
    sx, sy, sz = np.sin(a[..., 0]), np.sin(a[..., 1]), np.sin(a[..., 2])
    one, zero = np.ones_like(cx), np.zeros_like(cx)
    Rx = np.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx], -1).reshape(*a.shape[:-1], 3, 3)
    Ry = np.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy], -1).reshape(*a.shape[:-1], 3, 3)
    Rz = np.stack([cz, -sz, zero, sz, cz, zero, zero, zero, one], -1).reshape(*a.shape[:-1], 3, 3)
    return Rz @ Ry @ Rx


def perturb_poses(poses: np.ndarray, rng: np.random.Generator, *, euler_std_deg: float = EULER_STD_DEG,
                  translation_std_m=TRANSLATION_STD_M) -> np.ndarray:
    """Perturbed copies of object-to-camera poses (N, 4, 4): rotation about the object's centre, then a shift."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    n = len(poses)
    out = poses.copy()
    R = euler_matrix(np.radians(rng.normal(0.0, euler_std_deg, size=(n, 3))))
    out[:, :3, :3] = R @ poses[:, :3, :3]
    out[:, :3, 3] = poses[:, :3, 3] + rng.normal(0.0, 1.0, size=(n, 3)) * np.asarray(translation_std_m)
    return out


def perturbed_ground_truth(dataset, seed: int = 0, *, targets_only: bool = True, min_visib_fract: float = 0.0,
                           euler_std_deg: float = EULER_STD_DEG, translation_std_m=TRANSLATION_STD_M) -> list:
    """Initial estimates for a BOP dataset: its ground-truth poses perturbed (``PoseEstimate`` list, score 1).

    With ``targets_only`` (and a test_targets_bop19.json) only the target images are used.
    """
    from .results import PoseEstimate

    rng = np.random.default_rng(seed)
    out = []
    use_targets = targets_only and dataset.targets is not None
    for image in dataset.images(targets_only=use_targets):
        insts = [i for i in image.instances if (i.visib_fract is None or i.visib_fract >= min_visib_fract)]
        if not insts:
            continue
        poses = perturb_poses(np.stack([i.pose for i in insts]), rng, euler_std_deg=euler_std_deg,
                              translation_std_m=translation_std_m)
        out += [PoseEstimate(image.scene_id, image.im_id, i.obj_id, p) for i, p in zip(insts, poses)]
    return out
