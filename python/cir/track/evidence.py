"""Whether a tracked object is still where its pose says: the evidence a tracker declares it lost on.

The object is rendered at its pose (depth only, in a window around its projected box) and the
render is held against the image:

* **in view**: the share of the rendered silhouette that falls inside the image (an object that
  left the view has none);
* with depth, each rendered pixel with a measured depth, away from the silhouette's edge (where
  a pose a few millimetres off already shows the background; a silhouette too small for that is
  judged whole), is **agreeing** (within ``tol``),
  **occluded** (something measured in front of it: says nothing about the object) or
  **contradicting** (the measured surface lies behind it: the object is not there).
  ``depth_agreement`` = agreeing / (agreeing + contradicting), and ``depth_support`` = agreeing /
  all of them: the share of the visible surface the sensor actually confirms. A pose pushed behind
  the scene is "occluded" everywhere, which contradicts nothing; only the support shows it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

MIN_PIXELS = 20  # fewer rendered pixels with depth than this: no verdict from depth
EDGE = 3  # pixels of the silhouette's rim left out of the depth verdict


@dataclass
class Evidence:
    in_view: float  # share of the silhouette inside the image, in [0, 1]
    pixels: int  # rendered pixels inside the image
    agreeing: int = 0  # rendered pixels (inside, off the rim, with a measured depth) the sensor confirms
    occluded: int = 0  # ... with something measured in front of them
    contradicting: int = 0  # ... whose measured surface lies behind them
    moved: float = 0.0  # how far this frame's refinement moved the object's centre, in diameters

    @property
    def judged(self) -> int:
        return self.agreeing + self.occluded + self.contradicting

    @property
    def depth_agreement(self) -> float | None:
        """agreeing / (agreeing + contradicting); None without depth or with too few such pixels."""
        n = self.agreeing + self.contradicting
        return self.agreeing / n if n >= MIN_PIXELS else None

    @property
    def depth_support(self) -> float | None:
        """agreeing / judged; None without depth or with too few judged pixels."""
        return self.agreeing / self.judged if self.judged >= MIN_PIXELS else None


def _silhouette_box(obj: Any, pose: np.ndarray, K: np.ndarray) -> tuple[float, float, float, float] | None:
    """Projected box (x0, y0, x1, y1) of the object's bounding-box corners; None if any is behind the camera."""
    corners = np.asarray(getattr(obj, "bbox_corners", obj.points), np.float64)
    X = corners @ pose[:3, :3].T + pose[:3, 3]
    if np.any(X[:, 2] <= 1e-3):
        return None
    u = K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2]
    v = K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]
    return float(u.min()), float(v.min()), float(u.max()), float(v.max())


def evidence(renderer: Any, obj_id: Any, obj: Any, pose: np.ndarray, K: np.ndarray, size: tuple[int, int],
             depth: np.ndarray | None = None, tol: float = 0.01) -> Evidence:
    """The :class:`Evidence` of one object at ``pose`` in an image of ``size`` (H, W)."""
    H, W = size
    box = _silhouette_box(obj, pose, K)
    if box is None:
        return Evidence(0.0, 0)
    x0, y0 = int(np.floor(box[0])) - 1, int(np.floor(box[1])) - 1
    x1, y1 = int(np.ceil(box[2])) + 2, int(np.ceil(box[3])) + 2
    w, h = x1 - x0, y1 - y0
    if w <= 0 or h <= 0 or w * h > 64 * H * W:  # absurdly large: too near the camera to judge
        return Evidence(0.0, 0)
    Kw = np.array(K, np.float64)
    Kw[0, 2] -= x0
    Kw[1, 2] -= y0
    rendered = renderer.render(obj_id, pose, Kw, rgb=False, width=w, height=h).depth[0]
    mask = rendered > 0
    total = int(mask.sum())
    if total == 0:
        return Evidence(0.0, 0)
    # the window's part inside the image
    ix0, iy0, ix1, iy1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
    if ix0 >= ix1 or iy0 >= iy1:
        return Evidence(0.0, 0)
    inner = np.zeros_like(mask)
    inner[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0] = True
    seen = mask & inner
    pixels = int(seen.sum())
    counts = (0, 0, 0)
    if depth is not None and pixels:
        import cv2

        d_obs = np.zeros_like(rendered)
        d_obs[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0] = depth[iy0:iy1, ix0:ix1]
        core = cv2.erode(mask.astype(np.uint8), np.ones((2 * EDGE + 1, 2 * EDGE + 1), np.uint8)).astype(bool)
        if (seen & core).sum() < MIN_PIXELS:  # a silhouette too small to leave its rim out: judge all of it
            core = mask
        valid = seen & core & (d_obs > 0)
        gap = d_obs[valid] - rendered[valid]
        tolerance = np.maximum(tol, 0.02 * rendered[valid])
        agree = int((np.abs(gap) <= tolerance).sum())
        behind = int((gap > tolerance).sum())
        counts = (agree, int(valid.sum()) - agree - behind, behind)
    return Evidence(pixels / total, pixels, *counts)
