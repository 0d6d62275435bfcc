"""Correspondences induced by a pose: where each pixel lands in the other view.

render -> image: ``Pi(G Gr^-1 Pi^-1(x_r, d_r))``; image -> render: ``Pi(Gr G^-1 Pi^-1(x_i, d_i))``.
Both are (u, v, inverse depth) on the correspondence grid. Pixels without depth
(or that land behind a camera) get their own pixel and inverse depth 0.
"""
from __future__ import annotations

import torch

from ..geometry import lift, project, se3_inv, transform_points

MIN_DEPTH = 1e-3


def _project_safe(Y: torch.Tensor, valid: torch.Tensor, uv: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    valid = valid & (Y[..., 2] > MIN_DEPTH)
    Ys = torch.where(valid[..., None], Y, torch.ones_like(Y))
    p = project(Ys, K)
    fallback = torch.cat([uv, torch.zeros_like(uv[..., :1])], -1)
    return torch.where(valid[..., None], p, fallback)


def induced_r2i(G: torch.Tensor, Gr: torch.Tensor, K: torch.Tensor, invd_r: torch.Tensor) -> torch.Tensor:
    """(B, N, H, W, 3) image coordinates of render pixels under pose G (B, 4, 4)."""
    Kp = K[:, None, None, None]
    X, valid, _, uv = lift(invd_r, Kp)
    A = G[:, None] @ se3_inv(Gr)
    return _project_safe(transform_points(A[:, :, None, None], X), valid, uv, Kp)


def induced_i2r(G: torch.Tensor, Gr: torch.Tensor, K: torch.Tensor, invd_i: torch.Tensor) -> torch.Tensor:
    """(B, N, H, W, 3) render coordinates of crop pixels (inverse depth invd_i (B, H, W)) under G."""
    Kp = K[:, None, None, None]
    N = Gr.shape[1]
    X, valid, _, uv = lift(invd_i[:, None].expand(-1, N, -1, -1), Kp)
    A = Gr @ se3_inv(G)[:, None]
    return _project_safe(transform_points(A[:, :, None, None], X), valid, uv, Kp)


def induced(G, Gr, K, invd_r, invd_i) -> tuple[torch.Tensor, torch.Tensor]:
    return induced_r2i(G, Gr, K, invd_r), induced_i2r(G, Gr, K, invd_i)
