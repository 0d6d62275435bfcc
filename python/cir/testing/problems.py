"""Synthetic BD-PnP problems, shared by the tests and the benchmarks.

:func:`bdpnp_problem` builds a BD-PnP instance whose targets are made exactly
from a known pose, so a correct solver must recover that pose.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import torch

from ..geometry import lift, pixel_grid, project, se3_exp, se3_inv, so3_exp, transform_points
from ..refine.views import render_poses


@dataclass
class BdpnpProblem:
    G_true: torch.Tensor  # (B, 4, 4)
    G0: torch.Tensor  # (B, 4, 4) perturbed start
    Gr: torch.Tensor  # (B, N, 4, 4)
    K: torch.Tensor  # (B, 3, 3)
    invd_r: torch.Tensor  # (B, N, H, W)
    tgt_r2i: torch.Tensor  # (B, N, H, W, 3)
    w_r2i: torch.Tensor
    invd_i: torch.Tensor  # (B, H, W)
    tgt_i2r: torch.Tensor
    w_i2r: torch.Tensor

    def args(self) -> tuple:
        return (self.G0, self.Gr, self.K, self.invd_r, self.tgt_r2i, self.w_r2i,
                self.invd_i, self.tgt_i2r, self.w_i2r)


def _blob_inverse_depth(B, n, H, W, gen, dtype) -> torch.Tensor:
    """Smooth random surfaces ~0.5-0.7 m away inside an ellipse, 0 (empty) outside."""
    uv = pixel_grid(H, W, dtype=dtype)
    x = (uv[..., 0] / (W - 1) - 0.5) * 2
    y = (uv[..., 1] / (H - 1) - 0.5) * 2
    phase = torch.rand(B, n, 3, generator=gen, dtype=dtype) * 2 * math.pi
    z = 0.6 + 0.04 * torch.sin(3 * x + phase[..., 0, None, None]) + 0.03 * torch.cos(4 * y + phase[..., 1, None, None])
    inside = (x / 0.8) ** 2 + (y / 0.75) ** 2 < 1
    return torch.where(inside, 1 / z, torch.zeros_like(z))


def bdpnp_problem(
    B: int = 1,
    N: int = 7,
    H: int = 60,
    W: int = 80,
    rot_deg: float = 15.0,
    trans_m: float = 0.03,
    seed: int = 0,
    dtype: torch.dtype = torch.float64,
    holes: float = 0.0,
    noise: float = 0.0,
    generator: Optional[torch.Generator] = None,
) -> BdpnpProblem:
    """A BD-PnP instance with exact (``noise=0``) targets from a known pose.

    The start pose is the truth perturbed by ``rot_deg`` degrees about a random
    axis and ``trans_m`` metres along a random direction. ``holes`` is the
    fraction of crop pixels whose depth is missing.
    """
    gen = generator or torch.Generator().manual_seed(seed)
    f = 1.1 * W
    K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], dtype=dtype).expand(B, 3, 3).clone()
    R_obj = so3_exp(torch.randn(B, 3, generator=gen, dtype=dtype))
    G_true = torch.eye(4, dtype=dtype).repeat(B, 1, 1)
    G_true[:, :3, :3] = R_obj
    G_true[:, :3, 3] = torch.tensor([0.0, 0.0, 0.6], dtype=dtype) + 0.02 * torch.randn(B, 3, generator=gen, dtype=dtype)

    def random_twist(rot: float, trans: float) -> torch.Tensor:
        axis = torch.nn.functional.normalize(torch.randn(B, 3, generator=gen, dtype=dtype), dim=-1)
        direction = torch.nn.functional.normalize(torch.randn(B, 3, generator=gen, dtype=dtype), dim=-1)
        return torch.cat([direction * trans, axis * rot], dim=-1)

    G0 = se3_exp(random_twist(math.radians(rot_deg), trans_m)) @ G_true
    # renders around a previous estimate, as in the refiner: views rotate about the object's axes
    G_est = se3_exp(random_twist(math.radians(rot_deg) / 2, trans_m / 2)) @ G_true
    Gr = render_poses(G_est, N)

    Kp = K[:, None, None, None]
    invd_r = _blob_inverse_depth(B, N, H, W, gen, dtype)
    invd_i = _blob_inverse_depth(B, 1, H, W, gen, dtype)[:, 0]
    if holes > 0:
        invd_i = torch.where(torch.rand(B, H, W, generator=gen, dtype=dtype) < holes, torch.zeros_like(invd_i), invd_i)

    X_r = lift(invd_r, Kp)[0]
    tgt_r2i = project(transform_points((G_true[:, None] @ se3_inv(Gr))[:, :, None, None], X_r), Kp)
    X_i = lift(invd_i[:, None], Kp)[0]
    tgt_i2r = project(transform_points((Gr @ se3_inv(G_true)[:, None])[:, :, None, None], X_i), Kp)
    if noise > 0:
        tgt_r2i = tgt_r2i + noise * torch.randn(tgt_r2i.shape, generator=gen, dtype=dtype) * torch.tensor([1, 1, 1e-3], dtype=dtype)
        tgt_i2r = tgt_i2r + noise * torch.randn(tgt_i2r.shape, generator=gen, dtype=dtype) * torch.tensor([1, 1, 1e-3], dtype=dtype)
    w_r2i = (invd_r > 0)[..., None].to(dtype).expand(B, N, H, W, 3).clone()
    w_i2r = (invd_i > 0)[:, None, ..., None].to(dtype).expand(B, N, H, W, 3).clone()
    return BdpnpProblem(G_true, G0, Gr, K, invd_r, tgt_r2i.contiguous(), w_r2i, invd_i, tgt_i2r.contiguous(), w_i2r)
