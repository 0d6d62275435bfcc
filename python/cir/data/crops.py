"""Object-centred crops (the authors' rule) and the initial translation from a box.

The crop of an object at its current pose estimate is centred on the
projection of the object origin. Its half-width is the largest horizontal
distance from that centre to the edges of the box of the projected model
points (and of a detection box, if given), its half-height likewise, grown
to the 4:3 aspect ratio and multiplied by the padding 1.4. RGB, depth and
mask are resampled to 320x240 and the intrinsics adjusted to match.

Pixel coordinates have pixel centres at integers (OpenCV, BOP). A box
(x1, y1, x2, y2) is continuous: output pixel j covers the source interval
x1 + [j, j + 1] * (x2 - x1) / width, so the box edge x1 is the left edge of
output pixel 0. Hence, with a = width / (x2 - x1)::

    u_crop = a * (u - x1) - 0.5        K_crop: fx' = a fx,  cx' = a (cx - x1) - 0.5

All functions are batched over N objects and run on torch tensors (numpy
arrays are accepted and converted).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

from ..geometry import transform_points

CROP_SIZE = (320, 240)  # (width, height) of the refiner's crops
PADDING = 1.4


def _tensor(x: Any, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    t = torch.as_tensor(x)
    return t.to(dtype) if dtype is not None and t.dtype != dtype else t


def _batched_K(K: Any, n: int) -> torch.Tensor:
    K = _tensor(K, torch.float64)
    if K.shape == (3, 3):
        K = K.expand(n, 3, 3)
    if K.shape != (n, 3, 3):
        raise ValueError(f"K: expected (3, 3) or ({n}, 3, 3), got {tuple(K.shape)}")
    return K


def project_points(points: Any, K: Any, poses: Any, z_min: float = 0.1) -> torch.Tensor:
    """(N, P, 2) pixel coordinates of model points (P, 3) or (N, P, 3) at poses (N, 4, 4).

    Depths are clamped to at least ``z_min`` metres, so points behind the
    camera still give finite (if meaningless) coordinates, as the authors do.
    """
    poses = _tensor(poses, torch.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses: expected (N, 4, 4), got {tuple(poses.shape)}")
    n = poses.shape[0]
    points = _tensor(points, torch.float64)
    if points.ndim == 2:
        points = points.expand(n, *points.shape)
    if points.ndim != 3 or points.shape[0] != n or points.shape[2] != 3:
        raise ValueError(f"points: expected (P, 3) or ({n}, P, 3), got {tuple(points.shape)}")
    K = _batched_K(K, n)
    X = transform_points(poses[:, None], points)
    z = X[..., 2].clamp(min=z_min)
    u = K[:, None, 0, 0] * X[..., 0] / z + K[:, None, 0, 2]
    v = K[:, None, 1, 1] * X[..., 1] / z + K[:, None, 1, 2]
    return torch.stack([u, v], dim=-1)


def crop_boxes(
    K: Any,
    poses: Any,
    points: Any,
    *,
    obs_boxes: Any = None,
    padding: float = PADDING,
    aspect: float = CROP_SIZE[0] / CROP_SIZE[1],
) -> torch.Tensor:
    """(N, 4) crop boxes (x1, y1, x2, y2) by the authors' rule (see the module docstring).

    Args:
        K: (3, 3) or (N, 3, 3) intrinsics.
        poses: (N, 4, 4) current pose estimates.
        points: (P, 3) or (N, P, 3) model points in metres.
        obs_boxes: optional (N, 4) observed (detection) boxes that the crop must contain too.
        padding: growth factor of the tight box (1.4).
        aspect: width / height of the crop (4:3).
    """
    uv = project_points(points, K, poses)
    centre = project_points(torch.zeros(1, 3, dtype=torch.float64), K, poses)[:, 0]
    edges_x = [uv[..., 0].min(1).values, uv[..., 0].max(1).values]
    edges_y = [uv[..., 1].min(1).values, uv[..., 1].max(1).values]
    if obs_boxes is not None:
        obs = _tensor(obs_boxes, torch.float64).reshape(-1, 4)
        if obs.shape[0] != uv.shape[0]:
            raise ValueError(f"obs_boxes: expected {uv.shape[0]} boxes, got {obs.shape[0]}")
        edges_x += [obs[:, 0], obs[:, 2]]
        edges_y += [obs[:, 1], obs[:, 3]]
    xdist = torch.stack([(e - centre[:, 0]).abs() for e in edges_x], 1).max(1).values
    ydist = torch.stack([(e - centre[:, 1]).abs() for e in edges_y], 1).max(1).values
    half_w = torch.maximum(xdist, ydist * aspect) * padding
    half_h = half_w / aspect
    # A degenerate box (all points at the centre) would give a zero-size crop.
    half_w = half_w.clamp(min=1.0)
    half_h = half_h.clamp(min=1.0 / aspect)
    return torch.stack([centre[:, 0] - half_w, centre[:, 1] - half_h, centre[:, 0] + half_w, centre[:, 1] + half_h], 1)


def crop_intrinsics(K: Any, boxes: Any, size: tuple[int, int] = CROP_SIZE) -> torch.Tensor:
    """(N, 3, 3) intrinsics of crops ``boxes`` (N, 4) resampled to ``size`` = (width, height)."""
    boxes = _tensor(boxes, torch.float64).reshape(-1, 4)
    K = _batched_K(K, boxes.shape[0]).clone()
    width, height = size
    ax = width / (boxes[:, 2] - boxes[:, 0])
    ay = height / (boxes[:, 3] - boxes[:, 1])
    out = K.clone()
    out[:, 0, 0] = ax * K[:, 0, 0]
    out[:, 0, 1] = ax * K[:, 0, 1]
    out[:, 0, 2] = ax * (K[:, 0, 2] - boxes[:, 0]) - 0.5
    out[:, 1, 1] = ay * K[:, 1, 1]
    out[:, 1, 2] = ay * (K[:, 1, 2] - boxes[:, 1]) - 0.5
    return out


def crop_transform(boxes: Any, size: tuple[int, int] = CROP_SIZE) -> torch.Tensor:
    """(N, 3, 3) maps from image pixel coordinates (u, v, 1) to crop pixel coordinates."""
    boxes = _tensor(boxes, torch.float64).reshape(-1, 4)
    width, height = size
    ax = width / (boxes[:, 2] - boxes[:, 0])
    ay = height / (boxes[:, 3] - boxes[:, 1])
    A = torch.zeros(boxes.shape[0], 3, 3, dtype=torch.float64)
    A[:, 0, 0], A[:, 0, 2] = ax, -ax * boxes[:, 0] - 0.5
    A[:, 1, 1], A[:, 1, 2] = ay, -ay * boxes[:, 1] - 0.5
    A[:, 2, 2] = 1.0
    return A


def _sampling_grid(boxes: torch.Tensor, size: tuple[int, int], image_size: tuple[int, int]) -> torch.Tensor:
    """grid_sample grid (N, h, w, 2) with align_corners=False: source pixel u -> (2u + 1) / W - 1."""
    width, height = size
    W, H = image_size
    j = torch.arange(width, dtype=torch.float64)
    i = torch.arange(height, dtype=torch.float64)
    # Centre of output pixel j in source pixel coordinates.
    u = boxes[:, 0, None] + (j[None] + 0.5) * (boxes[:, 2, None] - boxes[:, 0, None]) / width
    v = boxes[:, 1, None] + (i[None] + 0.5) * (boxes[:, 3, None] - boxes[:, 1, None]) / height
    gx = (2 * u + 1) / W - 1
    gy = (2 * v + 1) / H - 1
    n = boxes.shape[0]
    return torch.stack([gx[:, None, :].expand(n, height, width), gy[:, :, None].expand(n, height, width)], -1)


def _batched_images(images: Any, n: int, channels: bool, name: str) -> torch.Tensor:
    x = torch.as_tensor(images)
    want = 4 if channels else 3
    if x.ndim == want - 1:
        x = x.unsqueeze(0).expand(n, *x.shape)
    if x.ndim != want or x.shape[0] != n:
        layout = "(N, C, H, W) or (C, H, W)" if channels else "(N, H, W) or (H, W)"
        raise ValueError(f"{name}: expected {layout} with N={n}, got {tuple(x.shape)}")
    return x


def resample(images: Any, boxes: Any, size: tuple[int, int] = CROP_SIZE, mode: str = "bilinear") -> torch.Tensor:
    """Crop-and-resize (N, C, H, W) images to (N, C, h, w); outside the image is 0.

    ``mode``: ``"bilinear"``, ``"nearest"``, or ``"valid"`` (bilinear over
    non-zero pixels only, for depth: holes do not bleed into their neighbours,
    and output pixels with less than half valid support are 0).
    """
    boxes = _tensor(boxes, torch.float64).reshape(-1, 4)
    x = _batched_images(images, boxes.shape[0], True, "images")
    grid = _sampling_grid(boxes, size, (x.shape[-1], x.shape[-2])).to(device=x.device, dtype=torch.float32)
    xf = x.float()
    if mode in ("bilinear", "nearest"):
        return F.grid_sample(xf, grid, mode=mode, padding_mode="zeros", align_corners=False)
    if mode == "valid":
        valid = (xf != 0).float()
        num = F.grid_sample(xf * valid, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        den = F.grid_sample(valid, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        return torch.where(den > 0.5, num / den.clamp(min=1e-6), torch.zeros_like(num))
    raise ValueError(f"mode must be 'bilinear', 'nearest' or 'valid', got {mode!r}")


@dataclass
class Crops:
    """Crops of N objects, all of size (h, w)."""

    rgb: torch.Tensor  # (N, C, h, w) float32, same value range as the input
    K: torch.Tensor  # (N, 3, 3) float64 intrinsics of the crops
    boxes: torch.Tensor  # (N, 4) crop boxes (x1, y1, x2, y2) in the source image
    depth: torch.Tensor | None = None  # (N, h, w) float32 metres, 0 = none
    mask: torch.Tensor | None = None  # (N, h, w) bool


def crop_inputs(
    rgb: Any,
    K: Any,
    poses: Any,
    points: Any,
    *,
    depth: Any = None,
    mask: Any = None,
    obs_boxes: Any = None,
    size: tuple[int, int] = CROP_SIZE,
    padding: float = PADDING,
    depth_mode: str = "nearest",
) -> Crops:
    """Crop the image (and depth, mask) around each of N objects at its pose estimate.

    Args:
        rgb: (N, C, H, W), or (C, H, W) shared by all objects.
        K: (3, 3) or (N, 3, 3) intrinsics of the image.
        poses: (N, 4, 4) pose estimates, metres.
        points: (P, 3) or (N, P, 3) model points, metres.
        depth: (N, H, W) or (H, W) metres, optional.
        mask: (N, H, W) or (H, W), optional.
        obs_boxes: optional (N, 4) detection boxes the crops must contain.
        size: (width, height) of the crops.
        depth_mode: ``"nearest"`` or ``"valid"`` (see :func:`resample`).
    """
    poses = _tensor(poses, torch.float64)
    if poses.ndim == 2:
        poses = poses[None]
    n = poses.shape[0]
    boxes = crop_boxes(K, poses, points, obs_boxes=obs_boxes, padding=padding, aspect=size[0] / size[1])
    out = Crops(rgb=resample(rgb, boxes, size, "bilinear"), K=crop_intrinsics(K, boxes, size), boxes=boxes)
    if depth is not None:
        d = _batched_images(depth, n, False, "depth")
        out.depth = resample(d[:, None], boxes, size, depth_mode)[:, 0]
    if mask is not None:
        m = _batched_images(mask, n, False, "mask")
        out.mask = resample(m[:, None].float(), boxes, size, "nearest")[:, 0] > 0.5
    return out


def translation_from_box(boxes: Any, K: Any, diameter: Any) -> torch.Tensor:
    """(N, 3) translations putting the object centre on the box centre, at the depth where
    its diameter spans the box's larger side.

    Args:
        boxes: (N, 4) or (4,) boxes (x1, y1, x2, y2) in pixels.
        K: (3, 3) or (N, 3, 3) intrinsics.
        diameter: object diameter(s) in metres, scalar or (N,).
    """
    boxes = _tensor(boxes, torch.float64).reshape(-1, 4)
    n = boxes.shape[0]
    K = _batched_K(K, n)
    diameter = _tensor(diameter, torch.float64).reshape(-1).expand(n)
    w = boxes[:, 2] - boxes[:, 0]
    h = boxes[:, 3] - boxes[:, 1]
    if torch.any(w <= 0) or torch.any(h <= 0):
        raise ValueError("boxes must have x2 > x1 and y2 > y1")
    if torch.any(diameter <= 0):
        raise ValueError("diameter must be positive")
    # Angular size of the box's larger side (in units of the focal length).
    span = torch.maximum(w / K[:, 0, 0], h / K[:, 1, 1])
    z = diameter / span
    uc, vc = (boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2
    x = (uc - K[:, 0, 2]) / K[:, 0, 0] * z
    y = (vc - K[:, 1, 2]) / K[:, 1, 1] * z
    return torch.stack([x, y, z], 1)


def mask_to_box(mask: Any) -> torch.Tensor:
    """(x1, y1, x2, y2) box enclosing the pixels of a (H, W) mask.

    The box edges are pixel edges in the continuous convention above
    (pixel x spans [x - 0.5, x + 0.5]). An empty mask is an error.
    """
    m = torch.as_tensor(mask)
    if m.ndim != 2:
        raise ValueError(f"mask: expected (H, W), got {tuple(m.shape)}")
    ys, xs = torch.nonzero(m, as_tuple=True)
    if len(xs) == 0:
        raise ValueError("mask is empty: no object pixels to take a box from")
    return torch.tensor([xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5], dtype=torch.float64)
