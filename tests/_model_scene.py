"""Tiny synthetic inputs for the cir.model tests: a textured plane seen by a crop and N renders."""
from __future__ import annotations

import torch

from cir.geometry import pixel_grid, project, se3_exp, se3_inv, transform_points, unproject
from cir.model import NetworkConfig
from cir.correspondence import PairBatch

TINY = NetworkConfig(
    feature_dim=8, hidden_dim=8, context_dim=8, encoder_dim=4, corr_levels=2, corr_radius=1, corr_hidden=8,
    motion_hidden=8, motion_dim=4, head_dim=8, agg_dim=8, crop_height=32, crop_width=48,
)


def induced(G, Gr, K, render_invd, crop_invd):
    """The loop's induced correspondences, both directions, (B, N, H, W, 3)."""
    B, N, H, W = render_invd.shape
    uv = pixel_grid(H, W, dtype=G.dtype)
    Kp = K[:, None, None, None]
    safe = lambda d: torch.where(d > 0, d, torch.ones_like(d))  # noqa: E731
    Xr = unproject(torch.cat([uv.expand(B, N, H, W, 2), safe(render_invd)[..., None]], -1), Kp)
    r2i = project(transform_points((G[:, None] @ se3_inv(Gr))[:, :, None, None], Xr), Kp)
    Xi = unproject(torch.cat([uv.expand(B, H, W, 2), safe(crop_invd)[..., None]], -1), K[:, None, None])
    i2r = project(transform_points((Gr @ se3_inv(G)[:, None])[:, :, None, None], Xi[:, None]), Kp)
    return r2i, i2r


def scene(B=2, N=2, H4=8, W4=12, dtype=torch.float64, rgb_only=False, seed=0):
    """PairBatch, current pose G (B, 4, 4) and the induced correspondences at G."""
    g = torch.Generator().manual_seed(seed)
    Hc, Wc = 4 * H4, 4 * W4
    K = torch.tensor([[10.0, 0, (W4 - 1) / 2], [0, 10.0, (H4 - 1) / 2], [0, 0, 1]], dtype=dtype).expand(B, 3, 3)
    G = torch.eye(4, dtype=dtype).repeat(B, 1, 1)
    G[:, 2, 3] = 1.0
    xi = torch.zeros(B, N, 6, dtype=dtype)
    xi[..., 3:] = 0.05 * torch.randn(B, N, 3, generator=g, dtype=dtype)  # small rotations about the object
    Gr = G[:, None] @ se3_exp(xi)
    mask = torch.zeros(B, H4, W4, dtype=torch.bool)
    mask[:, 1:-1, 2:-2] = True
    crop_invd = torch.where(mask, torch.full((B, H4, W4), 1.0, dtype=dtype), torch.zeros((), dtype=dtype))
    crop_invd[0, 3, 4] = 0.0  # a hole in the sensor depth
    render_invd = crop_invd[:, None].repeat(1, N, 1, 1) * (1 + 0.02 * torch.arange(N, dtype=dtype))[:, None, None]
    render_invd[:, :, 3, 4] = 1.0
    render_mask = mask[:, None].repeat(1, N, 1, 1)
    pairs = PairBatch(
        crop_rgb=torch.rand(B, 3, Hc, Wc, generator=g, dtype=dtype),
        crop_invd=crop_invd,
        crop_mask=mask,
        render_rgb=torch.rand(B, N, 3, Hc, Wc, generator=g, dtype=dtype),
        render_invd=render_invd,
        render_mask=render_mask,
        K=K.clone(),
        Gr=Gr,
        rgb_only=rgb_only,
    )
    r2i, i2r = induced(G, Gr, K, render_invd, crop_invd)
    return pairs, G, r2i, i2r

