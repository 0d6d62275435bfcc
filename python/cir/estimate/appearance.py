"""Does the render at a pose look like the image? Texture agreement for telling apart poses
whose silhouettes and depths agree (a textured cube turned by a quarter, a labelled can turned
about its axis), which the mask-and-depth score of :mod:`cir.estimate.scoring` cannot.

Each pose is rendered in a crop around itself (cir's renderer, the refiner's crops), and the
image gradients of the crop and of the render are compared on the object's pixels, away from its
silhouette (the outline is the geometric score's, and its contrast with the background would
dominate): the normalised correlation of the two gradient fields,

    agreement = max(0, sum <g_image, g_render> / sqrt(sum |g_image|^2 * sum |g_render|^2)),

in [0, 1]. Gradients ignore a brightness offset and scale between the renderer's lighting and the
scene's. Where the render has no texture (a flat-coloured object) the agreement carries little
information; :func:`texture_strength` says how much the render had.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import torch
import torch.nn.functional as F

from ..data.crops import crop_inputs
from ..refine.views import render_views

CROP_SIZE = (128, 96)  # (width, height): fine enough for texture, a few ms a render
_SOBEL = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]]) / 8.0


@dataclass
class Appearance:
    agreement: torch.Tensor  # (N,) in [0, 1]
    texture: torch.Tensor  # (N,) mean gradient magnitude of the render on the object's inner pixels


def _grey(rgb: torch.Tensor) -> torch.Tensor:
    w = torch.tensor([0.299, 0.587, 0.114], dtype=rgb.dtype).view(1, 3, 1, 1)
    return (rgb * w).sum(1, keepdim=True)


def _gradients(grey: torch.Tensor) -> torch.Tensor:
    """(N, 2, H, W) Sobel x and y of (N, 1, H, W)."""
    k = torch.stack([_SOBEL, _SOBEL.T])[:, None].to(grey.dtype)
    return F.conv2d(F.pad(grey, (1, 1, 1, 1), mode="replicate"), k)


def appearance(rgb: torch.Tensor, K: torch.Tensor, poses: torch.Tensor, points: torch.Tensor,
               obj_ids: Sequence[Any], renderer: Any, *, size: tuple[int, int] = CROP_SIZE,
               inner: int = 2) -> Appearance:
    """Texture agreement of N poses with the image.

    Args:
        rgb: (3, H, W) float image in [0, 1].
        K: (3, 3) intrinsics.
        poses: (N, 4, 4) object-to-camera poses, metres.
        points: (N, P, 3) model points (the crop boxes).
        obj_ids: N renderer keys.
        renderer: a ``cir.render.Renderer`` knowing the objects.
        inner: pixels of the silhouette's border left out (its outline).
    """
    poses = poses.to(torch.float64)
    crops = crop_inputs(rgb, K, poses, points, size=size)
    renders = render_views(renderer, obj_ids, poses[:, None], crops.K, size)
    on = (renders.depth[:, 0] > 0).float()[:, None]
    if inner > 0:  # erode: min-pool of the mask
        on = -F.max_pool2d(-on, 2 * inner + 1, stride=1, padding=inner)
    g_img = _gradients(_grey(crops.rgb.float()))
    g_ren = _gradients(_grey(renders.rgb[:, 0].float()))
    dot = (on * (g_img * g_ren).sum(1, keepdim=True)).flatten(1).sum(1)
    e_img = (on * g_img.pow(2).sum(1, keepdim=True)).flatten(1).sum(1)
    e_ren = (on * g_ren.pow(2).sum(1, keepdim=True)).flatten(1).sum(1)
    agreement = (dot / (e_img * e_ren).sqrt().clamp_min(1e-12)).clamp(0, 1)
    area = on.flatten(1).sum(1).clamp_min(1)
    texture = (on * g_ren.pow(2).sum(1, keepdim=True).sqrt()).flatten(1).sum(1) / area
    return Appearance(agreement=torch.where(area > 1, agreement, torch.zeros_like(agreement)), texture=texture)
