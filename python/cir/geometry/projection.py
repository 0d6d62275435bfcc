"""Depth-augmented pinhole projection.

Pi(X) = (fx X/Z + cx, fy Y/Z + cy, 1/Z) maps a camera-frame point to pixel
coordinates plus inverse depth; Pi^-1 maps (u, v, d) back. Carrying inverse
depth lets the BD-PnP solver use depth as a third residual component.

Intrinsics K are (..., 3, 3) whose leading dimensions broadcast against the
points' leading dimensions (e.g. K[:, None, None] for (B, H, W, 3) points).
"""
from __future__ import annotations

import torch


def _intrinsics(K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"expected intrinsics K of shape (..., 3, 3), got {tuple(K.shape)}")
    return K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]


def project(X: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """(u, v, 1/Z) of camera-frame points X (..., 3)."""
    fx, fy, cx, cy = _intrinsics(K)
    x, y, z = X.unbind(-1)
    d = 1.0 / z
    return torch.stack([fx * x * d + cx, fy * y * d + cy, d], dim=-1)


def project_jacobian(X: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """d Pi / d X, shape (..., 3, 3)."""
    fx, fy, _, _ = _intrinsics(K)
    x, y, z = X.unbind(-1)
    d = 1.0 / z
    o = torch.zeros_like(d)
    fx, fy = fx.expand_as(d), fy.expand_as(d)
    rows = [fx * d, o, -fx * x * d * d, o, fy * d, -fy * y * d * d, o, o, -d * d]
    return torch.stack(rows, dim=-1).reshape(*d.shape, 3, 3)


def unproject(uvd: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame points from (u, v, inverse depth) (..., 3); inverse of :func:`project`."""
    fx, fy, cx, cy = _intrinsics(K)
    u, v, d = uvd.unbind(-1)
    z = 1.0 / d
    return torch.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], dim=-1)


def unproject_jacobian(uvd: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """d Pi^-1 / d (u, v, d), shape (..., 3, 3)."""
    fx, fy, cx, cy = _intrinsics(K)
    u, v, d = uvd.unbind(-1)
    z = 1.0 / d
    o = torch.zeros_like(z)
    fx, fy, cx, cy = (k.expand_as(z) for k in (fx, fy, cx, cy))
    rows = [z / fx, o, -(u - cx) / fx * z * z, o, z / fy, -(v - cy) / fy * z * z, o, o, -z * z]
    return torch.stack(rows, dim=-1).reshape(*z.shape, 3, 3)


def pixel_grid(height: int, width: int, dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
    """(H, W, 2) pixel coordinates (x, y) with pixel centres at integers."""
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device), torch.arange(width, dtype=dtype, device=device), indexing="ij"
    )
    return torch.stack([xs, ys], dim=-1)


def inverse_depth(depth: torch.Tensor) -> torch.Tensor:
    """1 / depth where depth > 0, else 0 (missing)."""
    valid = depth > 0
    return torch.where(valid, 1.0 / torch.where(valid, depth, torch.ones_like(depth)), torch.zeros_like(depth))


def lift(invd: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Back-project every pixel of a (..., H, W) inverse-depth map (0 = missing).

    Returns points X (..., H, W, 3), validity (invd > 0), the safe inverse depth (1 where
    missing, so X stays finite) and the pixel coordinates (..., H, W, 2). K broadcasts
    against (..., H, W).
    """
    H, W = invd.shape[-2:]
    valid = invd > 0
    d = torch.where(valid, invd, torch.ones_like(invd))
    uv = pixel_grid(H, W, dtype=invd.dtype, device=invd.device).expand(*invd.shape, 2)
    return unproject(torch.cat([uv, d[..., None]], dim=-1), K), valid, d, uv


__all__ = ["project", "project_jacobian", "unproject", "unproject_jacobian", "pixel_grid", "inverse_depth", "lift"]
