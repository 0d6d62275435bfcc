"""Input checks of the refiner, each with a message that says what is wrong and how to fix it."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

MAX_TRANSLATION_M = 20.0  # farther than this is almost surely a translation given in millimetres
DEPTH_RATIO = 3.0  # observed / expected depth beyond this factor (either way) on most pixels: wrong units
DEPTH_MIN_PIXELS = 20  # fewer valid depth pixels in the object's box than this: no verdict
# wrong units put (nearly) every pixel off; occlusion or a poor initial pose only some (63% measured
# on a held-out image, an object mostly hidden in front of a far background)
DEPTH_OFF_FRACTION = 0.8
FAR_DIAMETERS = 100.0  # an object farther than this many diameters gets a warning


def _array(x: Any, name: str) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x)
    except Exception as err:
        raise TypeError(f"{name}: expected an array, got {type(x).__name__} ({err})") from None


def check_rgb(rgb: Any) -> np.ndarray:
    """(H, W, 3) uint8, or float in [0, 1] -> float32 (H, W, 3) in [0, 1]."""
    a = _array(rgb, "rgb")
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"rgb: expected an (H, W, 3) image, got shape {a.shape}")
    if a.dtype == np.uint8:
        return a.astype(np.float32) / 255.0
    if not np.issubdtype(a.dtype, np.floating):
        raise TypeError(f"rgb: expected uint8 or float in [0, 1], got dtype {a.dtype}")
    if not np.all(np.isfinite(a)):
        raise ValueError("rgb: contains NaN or inf")
    if a.max() > 1.0 + 1e-6 or a.min() < -1e-6:
        raise ValueError(f"rgb: float images must lie in [0, 1], got [{a.min():.3g}, {a.max():.3g}] (pass uint8 for 0..255)")
    return a.astype(np.float32)


def check_depth(depth: Any, size: tuple[int, int]) -> np.ndarray:
    """(H, W) metres, 0 = missing -> float64; rejects empty maps and millimetres."""
    a = _array(depth, "depth")
    H, W = size
    if a.shape != (H, W):
        raise ValueError(f"depth: expected ({H}, {W}) like the image, got {a.shape}")
    if not np.issubdtype(a.dtype, np.floating) and not np.issubdtype(a.dtype, np.integer):
        raise TypeError(f"depth: expected a numeric array in metres, got dtype {a.dtype}")
    a = np.where(np.isfinite(a), a, 0).astype(np.float64)
    valid = a > 0
    if not valid.any():
        raise ValueError("depth: the depth map is empty (no pixel > 0); pass depth=None to refine from RGB only")
    if np.median(a[valid]) > 50:
        raise ValueError(f"depth: median {np.median(a[valid]):.4g}; depth must be in metres (divide millimetres by 1000)")
    return a


def check_K(K: Any, size: tuple[int, int]) -> np.ndarray:
    a = _array(K, "K").astype(np.float64)
    H, W = size
    if a.shape != (3, 3):
        raise ValueError(f"K: expected a (3, 3) intrinsic matrix, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("K: contains NaN or inf")
    if a[0, 0] <= 0 or a[1, 1] <= 0:
        raise ValueError(f"K: focal lengths must be positive, got fx={a[0, 0]:.4g}, fy={a[1, 1]:.4g}")
    if not np.allclose(a[2], [0, 0, 1]) or a[1, 0] != 0:
        raise ValueError(f"K: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {a.tolist()}")
    if not (0 <= a[0, 2] <= W and 0 <= a[1, 2] <= H):
        raise ValueError(f"K: principal point ({a[0, 2]:.4g}, {a[1, 2]:.4g}) lies outside the {W}x{H} image")
    return a


@dataclass(frozen=True)
class CheckedImage:
    """An image that passed :func:`check_image`: what ``Refiner.refine_checked`` takes, so that a
    caller refining one image several times (the estimator's stages) checks it once."""

    rgb: np.ndarray  # (H, W, 3) float32 in [0, 1]
    depth: np.ndarray | None  # (H, W) float64 metres, 0 = missing; None: RGB only
    K: np.ndarray  # (3, 3) float64

    @property
    def size(self) -> tuple[int, int]:
        return self.rgb.shape[:2]


def check_image(rgb: Any, depth: Any, K: Any) -> CheckedImage:
    """Check an image, its depth (None: RGB only) and intrinsics; ValueError/TypeError naming the bad one."""
    img = check_rgb(rgb)
    size = img.shape[:2]
    Kn = check_K(K, size)
    return CheckedImage(img, None if depth is None else check_depth(depth, size), Kn)


def pose_problem(pose: Any, K: np.ndarray, size: tuple[int, int], points: np.ndarray) -> str | None:
    """What is wrong with one initial pose (4, 4), or None if it can be refined."""
    P = _array(pose, "pose").astype(np.float64)
    if P.shape != (4, 4):
        return f"expected a 4x4 pose, got shape {P.shape}"
    if not np.all(np.isfinite(P)):
        return "pose contains NaN or inf"
    if np.abs(P[3] - [0, 0, 0, 1]).max() > 1e-6:
        return f"the bottom row is {P[3].tolist()}, not [0, 0, 0, 1]"
    R, t = P[:3, :3], P[:3, 3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        return "rotation is not orthonormal with det +1"
    if np.linalg.norm(t) > MAX_TRANSLATION_M:
        return (f"translation {np.round(t, 3).tolist()} is {np.linalg.norm(t):.4g} m from the camera; "
                "poses must be in metres (was t given in millimetres?)")
    if t[2] <= 0:
        return f"object centre is behind the camera (t_z = {t[2]:.4g} m)"
    X = points @ R.T + t
    front = X[:, 2] > 1e-3
    if not front.any():
        return "object is entirely behind the camera"
    uv = X[front, :2] / X[front, 2:] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    H, W = size
    inside = (uv[:, 0] >= -0.5) & (uv[:, 0] <= W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= H - 0.5)
    if not inside.any():
        return "object projects entirely outside the image"
    return None


def _projected_box(pose: np.ndarray, K: np.ndarray, size: tuple[int, int], points: np.ndarray):
    """Integer pixel box (x1, y1, x2, y2) of the points in front of the camera, clipped to the image; None if empty."""
    X = points @ pose[:3, :3].T + pose[:3, 3]
    X = X[X[:, 2] > 1e-3]
    if not len(X):
        return None
    uv = X[:, :2] / X[:, 2:] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    H, W = size
    x1, y1 = np.clip(np.floor(uv.min(axis=0)).astype(int), 0, [W, H])
    x2, y2 = np.clip(np.ceil(uv.max(axis=0)).astype(int) + 1, 0, [W, H])
    return (x1, y1, x2, y2) if x2 > x1 and y2 > y1 else None


def depth_units_problem(depth: np.ndarray, pose: np.ndarray, K: np.ndarray, points: np.ndarray) -> str | None:
    """A message when the observed depth inside the object's projected box disagrees with the initial
    pose's depth by more than ``DEPTH_RATIO`` on most pixels: depth in the wrong units (a wrong
    ``depth_scale``, an 8-bit image saved as depth). None when they agree or there is too little depth."""
    P = np.asarray(pose, np.float64)
    box = _projected_box(P, K, depth.shape, points)
    if box is None:
        return None
    x1, y1, x2, y2 = box
    patch = depth[y1:y2, x1:x2]
    observed = patch[patch > 0]
    if observed.size < DEPTH_MIN_PIXELS:
        return None
    expected = float(P[2, 3])
    ratio = observed / expected
    off = np.mean((ratio > DEPTH_RATIO) | (ratio < 1.0 / DEPTH_RATIO))
    if off <= DEPTH_OFF_FRACTION:
        return None
    return (f"the depth inside the object's box (median {np.median(observed):.4g} m) disagrees with the initial pose's "
            f"depth ({expected:.4g} m) by more than a factor {DEPTH_RATIO:g} on {100 * off:.0f}% of its pixels: depth "
            "in the wrong units? Check depth_scale (depth PNG value x depth_scale = mm) and that depth is in metres")


def image_depth_units_problem(depth: np.ndarray, poses: Sequence[np.ndarray], K: np.ndarray,
                              points: Sequence[np.ndarray]) -> str | None:
    """:func:`depth_units_problem` for a whole image: a message only when the depth disagrees with
    every initial pose (wrong units spoil the whole image; one object that disagrees while another
    agrees, or gives no verdict, is occluded or poorly initialised, and is refined). None otherwise."""
    problems = [depth_units_problem(depth, P, K, pts) for P, pts in zip(poses, points)]
    if not problems or not all(problems):
        return None
    return problems[0]


def far_object_warning(pose: np.ndarray, diameter: float) -> str | None:
    """A message when the object is more than ``FAR_DIAMETERS`` diameters from the camera."""
    distance = float(np.linalg.norm(np.asarray(pose, np.float64)[:3, 3]))
    if diameter > 0 and distance > FAR_DIAMETERS * diameter:
        return (f"the object is {distance:.4g} m from the camera, {distance / diameter:.0f} times its diameter "
                f"({diameter:.4g} m); it will cover few pixels (wrong units in t or in the model?)")
    return None
