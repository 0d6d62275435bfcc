"""Correspondences induced by a pose: where each pixel lands in the other view.

render -> image: ``Pi(G Gr^-1 Pi^-1(x_r, d_r))``; image -> render: ``Pi(Gr G^-1 Pi^-1(x_i, d_i))``.
Both are (u, v, inverse depth) on the correspondence grid. Pixels without depth
(or that land behind a camera) get their own pixel and inverse depth 0, unless
``clamp_depth > 0`` (the authors' conventions): then every depth is clamped to at
least ``clamp_depth``, every pixel is projected, and the projected Z is clamped to
at least ``min_z``.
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


def _clamped_points(invd: torch.Tensor, K: torch.Tensor, clamp_depth: float) -> torch.Tensor:
    # every pixel, its depth clamped from below (missing depth: clamp_depth itself)
    depth = torch.where(invd > 0, 1 / torch.where(invd > 0, invd, torch.ones_like(invd)), torch.zeros_like(invd))
    d = 1 / depth.clamp(min=clamp_depth)
    return lift(d, K)[0]


def _project_clamped(Y: torch.Tensor, K: torch.Tensor, min_z: float) -> torch.Tensor:
    return project(torch.cat([Y[..., :2], Y[..., 2:].clamp(min=min_z)], -1), K)


def induced_r2i(G: torch.Tensor, Gr: torch.Tensor, K: torch.Tensor, invd_r: torch.Tensor,
                clamp_depth: float = 0.0, min_z: float = 0.0) -> torch.Tensor:
    """(B, N, H, W, 3) image coordinates of render pixels under pose G (B, 4, 4)."""
    Kp = K[:, None, None, None]
    A = G[:, None] @ se3_inv(Gr)
    if clamp_depth > 0:
        return _project_clamped(transform_points(A[:, :, None, None], _clamped_points(invd_r, Kp, clamp_depth)),
                                Kp, min_z)
    X, valid, _, uv = lift(invd_r, Kp)
    return _project_safe(transform_points(A[:, :, None, None], X), valid, uv, Kp)


def induced_i2r(G: torch.Tensor, Gr: torch.Tensor, K: torch.Tensor, invd_i: torch.Tensor,
                clamp_depth: float = 0.0, min_z: float = 0.0) -> torch.Tensor:
    """(B, N, H, W, 3) render coordinates of crop pixels (inverse depth invd_i (B, H, W)) under G."""
    Kp = K[:, None, None, None]
    N = Gr.shape[1]
    A = Gr @ se3_inv(G)[:, None]
    invd = invd_i[:, None].expand(-1, N, -1, -1)
    if clamp_depth > 0:
        return _project_clamped(transform_points(A[:, :, None, None], _clamped_points(invd, Kp, clamp_depth)),
                                Kp, min_z)
    X, valid, _, uv = lift(invd, Kp)
    return _project_safe(transform_points(A[:, :, None, None], X), valid, uv, Kp)


def induced(G, Gr, K, invd_r, invd_i, clamp_depth: float = 0.0, min_z: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    return (induced_r2i(G, Gr, K, invd_r, clamp_depth, min_z),
            induced_i2r(G, Gr, K, invd_i, clamp_depth, min_z))
