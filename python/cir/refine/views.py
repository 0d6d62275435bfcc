"""Render poses around the current estimate, the renders, and the 1/4 correspondence grid.

The grid keeps every ``stride``-th crop pixel starting at ``offset = 1`` (as the
authors' ``[1::4, 1::4]``), so a render's depth on the grid is its exact depth at
those pixels and the grid intrinsics follow without approximation::

    u_grid = (u_crop - offset) / stride     fx' = fx / stride,  cx' = (cx - offset) / stride
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Hashable, Sequence

import numpy as np
import torch

from ..geometry import so3_exp

GRID_OFFSET = 1


def view_offsets(num_views: int, dtype=torch.float64) -> torch.Tensor:
    """Rotation vectors of the refiner's views: identity, then +-22.5 deg (and +-45 deg) about x, y, z."""
    vecs = [torch.zeros(3, dtype=dtype)]
    for angle in (22.5, 45.0):
        for axis in range(3):
            for sign in (1, -1):
                v = torch.zeros(3, dtype=dtype)
                v[axis] = sign * math.radians(angle)
                vecs.append(v)
    if num_views > len(vecs):
        raise ValueError(f"view_offsets: at most {len(vecs)} views, got {num_views}")
    return torch.stack(vecs[:num_views])


def render_poses(G: torch.Tensor, num_views: int) -> torch.Tensor:
    """(B, N, 4, 4) render poses: the estimate G (B, 4, 4) rotated about the object's own axes."""
    offsets = torch.eye(4, dtype=G.dtype).repeat(num_views, 1, 1)
    offsets[:, :3, :3] = so3_exp(view_offsets(num_views, G.dtype))
    return G[:, None] @ offsets[None]  # right-multiplied: rotations about the object frame


def grid_intrinsics(K: torch.Tensor, stride: int, offset: int = GRID_OFFSET) -> torch.Tensor:
    """Intrinsics (..., 3, 3) of the subsampled grid of a crop with intrinsics K."""
    K4 = K.clone()
    K4[..., 0, 0] = K[..., 0, 0] / stride
    K4[..., 0, 1] = K[..., 0, 1] / stride
    K4[..., 1, 1] = K[..., 1, 1] / stride
    K4[..., 0, 2] = (K[..., 0, 2] - offset) / stride
    K4[..., 1, 2] = (K[..., 1, 2] - offset) / stride
    return K4


def to_grid(x: torch.Tensor, stride: int, offset: int = GRID_OFFSET) -> torch.Tensor:
    """Subsample the last two (H, W) dimensions onto the grid."""
    return x[..., offset::stride, offset::stride]


@dataclass
class Renders:
    rgb: torch.Tensor  # (B, N, 3, H, W) float [0, 1]
    depth: torch.Tensor  # (B, N, H, W) metres, 0 = background


def render_views(renderer, obj_ids: Sequence[Hashable], Gr: torch.Tensor, K: torch.Tensor,
                 size: tuple[int, int], rgb: bool = True) -> Renders:
    """Render object b at its N poses Gr[b] (B, N, 4, 4) with crop intrinsics K[b] (B, 3, 3)."""
    w, h = size
    B, N = Gr.shape[:2]
    colours = torch.zeros(B, N, 3, h, w) if rgb else None
    depths = torch.zeros(B, N, h, w, dtype=torch.float64)
    for b, obj_id in enumerate(obj_ids):
        views = renderer.render(obj_id, Gr[b].detach().cpu().numpy(), K[b].detach().cpu().numpy(),
                                rgb=rgb, width=w, height=h)
        depths[b] = torch.from_numpy(views.depth.astype(np.float64))
        if rgb:
            colours[b] = torch.from_numpy(views.rgb).permute(0, 3, 1, 2).float() / 255.0
    return Renders(colours, depths)


def render_depth_on_grid(renderer, obj_ids: Sequence[Hashable], G: torch.Tensor, K4: torch.Tensor,
                         grid_size: tuple[int, int]) -> torch.Tensor:
    """(B, H4, W4) depth of each object at pose G[b], rendered straight onto the grid (RGB mode)."""
    w, h = grid_size
    out = torch.zeros(G.shape[0], h, w, dtype=torch.float64)
    for b, obj_id in enumerate(obj_ids):
        views = renderer.render(obj_id, G[b].detach().cpu().numpy(), K4[b].detach().cpu().numpy(),
                                rgb=False, width=w, height=h)
        out[b] = torch.from_numpy(views.depth[0].astype(np.float64))
    return out
