"""Training losses: geodesic pose loss, L1 flow loss, and their RAFT-weighted sum over iterations.

All are symmetry-aware: the ground truth of an object with discretised
symmetries S_s (model frame, identity first) is any of ``G_gt @ S_s``, and each
loss takes, per sample, the symmetry that fits best.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from ..geometry import se3_inv, se3_log
from ..refine.induced import induced_i2r, induced_r2i

EPS = 1e-12


def _safe_norm(x: torch.Tensor) -> torch.Tensor:
    # sqrt(|x|^2 + eps): a finite gradient at zero (the ground truth itself)
    return torch.sqrt((x * x).sum(-1) + EPS)


def stack_symmetries(symmetries: Sequence, dtype=torch.float64) -> torch.Tensor:
    """(B, S, 4, 4) from B arrays of (S_b, 4, 4) symmetries, padded with the identity.

    ``None`` stands for an object without symmetries (identity only).
    """
    mats = [np.eye(4)[None] if s is None else np.asarray(s, dtype=np.float64).reshape(-1, 4, 4) for s in symmetries]
    if any(len(m) == 0 for m in mats):
        raise ValueError("stack_symmetries: every object needs at least one (identity) symmetry")
    S = max(len(m) for m in mats)
    out = np.tile(np.eye(4), (len(mats), S, 1, 1))
    for b, m in enumerate(mats):
        out[b, : len(m)] = m
    return torch.from_numpy(out).to(dtype)


def _gt_candidates(G_gt: torch.Tensor, symmetries: torch.Tensor | None) -> torch.Tensor:
    """(B, S, 4, 4) equivalent ground-truth poses."""
    if symmetries is None:
        return G_gt[:, None]
    if symmetries.dim() != 4 or symmetries.shape[0] != G_gt.shape[0] or symmetries.shape[-2:] != (4, 4):
        raise ValueError(f"symmetries must be (B={G_gt.shape[0]}, S, 4, 4), got {tuple(symmetries.shape)}")
    return G_gt[:, None] @ symmetries.to(G_gt)


def pose_errors(G: torch.Tensor, G_gt: torch.Tensor, symmetries: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-sample (translation, rotation, index of the symmetry used), minimised over the symmetries.

    ``log(G_gt_s G^-1)`` = (tau, phi): translation part |tau| (metres), rotation |phi| (radians).
    """
    if G.shape != G_gt.shape or G.shape[-2:] != (4, 4) or G.dim() != 3:
        raise ValueError(f"pose_errors: G and G_gt must both be (B, 4, 4), got {tuple(G.shape)} and {tuple(G_gt.shape)}")
    cand = _gt_candidates(G_gt, symmetries)
    xi = se3_log(cand @ se3_inv(G)[:, None])  # (B, S, 6) = (v, w)
    tau, phi = _safe_norm(xi[..., :3]), _safe_norm(xi[..., 3:])
    best = (tau + phi).argmin(dim=1)
    pick = lambda x: x.gather(1, best[:, None])[:, 0]  # noqa: E731
    return pick(tau), pick(phi), best


def pose_metrics(G: torch.Tensor, G_gt: torch.Tensor, symmetries: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample plain errors at the symmetry the loss picks: translation |t - t_gt| (metres) and
    rotation angle (radians) of R R_gt^-1."""
    _, phi, best = pose_errors(G, G_gt, symmetries)
    cand = _gt_candidates(G_gt, symmetries)
    t_gt = cand[torch.arange(len(G)), best][:, :3, 3]
    return (G[:, :3, 3] - t_gt).norm(dim=-1), phi


def pose_loss(G: torch.Tensor, G_gt: torch.Tensor, symmetries: torch.Tensor | None = None) -> torch.Tensor:
    """(B,) geodesic loss |tau| + |phi| of the pose against the nearest symmetric ground truth."""
    tau, phi, _ = pose_errors(G, G_gt, symmetries)
    return tau + phi


def ground_truth_flow(G_gt: torch.Tensor, symmetries: torch.Tensor | None, Gr: torch.Tensor, K: torch.Tensor,
                      render_invd: torch.Tensor, crop_invd_gt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground-truth reprojections (B, S, N, H, W, 3) of render and crop pixels, per symmetry.

    ``crop_invd_gt`` is the object's inverse depth in the crop at the ground-truth pose (B, H, W),
    the same for every symmetry of the object.
    """
    cand = _gt_candidates(G_gt, symmetries)
    B, S = cand.shape[:2]
    rep = lambda x: x[:, None].expand(B, S, *x.shape[1:]).reshape(B * S, *x.shape[1:])  # noqa: E731
    flat = cand.reshape(B * S, 4, 4)
    r2i = induced_r2i(flat, rep(Gr), rep(K), rep(render_invd))
    i2r = induced_i2r(flat, rep(Gr), rep(K), rep(crop_invd_gt))
    return r2i.reshape(B, S, *r2i.shape[1:]), i2r.reshape(B, S, *i2r.shape[1:])


def flow_loss(tgt_r2i: torch.Tensor, tgt_i2r: torch.Tensor, gt_r2i: torch.Tensor, gt_i2r: torch.Tensor,
              mask_r2i: torch.Tensor, mask_i2r: torch.Tensor) -> torch.Tensor:
    """(B,) masked mean L1 (u, v) error of revised targets (B, N, H, W, 3) against the ground truth
    (B, S, N, H, W, 3), minimised over the symmetries S. Masks: (B, N, H, W).

    The nearest symmetry is found without a graph, then the loss is taken at it alone: the same
    value and gradient as a minimum over all S (whose gradient is the argmin's), without keeping
    S error maps per iteration for backward (a solid of revolution has hundreds of symmetries).
    """
    def per_symmetry(tgt, gt, mask):
        m = mask.to(tgt.dtype)[:, None]  # (B, 1, N, H, W)
        err = (tgt[:, None, ..., :2] - gt[..., :2].to(tgt.dtype)).abs().sum(-1)  # (B, S, N, H, W)
        return (err * m).sum((2, 3, 4)), m.sum((2, 3, 4))

    def mean_error(t_r2i, g_r2i, t_i2r, g_i2r):
        e1, n1 = per_symmetry(t_r2i, g_r2i, mask_r2i)
        e2, n2 = per_symmetry(t_i2r, g_i2r, mask_i2r)
        return (e1 + e2) / (n1 + n2).clamp(min=1)  # (B, S)

    if gt_r2i.shape[1] == 1:
        return mean_error(tgt_r2i, gt_r2i, tgt_i2r, gt_i2r)[:, 0]
    with torch.no_grad():
        best = mean_error(tgt_r2i.detach(), gt_r2i, tgt_i2r.detach(), gt_i2r).argmin(dim=1)
    rows = torch.arange(len(best), device=best.device)
    return mean_error(tgt_r2i, gt_r2i[rows, best][:, None], tgt_i2r, gt_i2r[rows, best][:, None])[:, 0]


def iteration_weights(n: int, gamma: float) -> list[float]:
    """RAFT's weights gamma^(n - 1 - i) for iterations i = 0..n-1 (the last weighs 1)."""
    if not 0 < gamma <= 1:
        raise ValueError(f"iteration_weights: gamma must be in (0, 1], got {gamma!r}")
    return [gamma ** (n - 1 - i) for i in range(n)]


def sequence_loss(poses: Sequence[torch.Tensor], revisions: Sequence[tuple[torch.Tensor, torch.Tensor]], G_gt: torch.Tensor,
                  symmetries: torch.Tensor | None, gt_r2i: torch.Tensor, gt_i2r: torch.Tensor,
                  mask_r2i: torch.Tensor, mask_i2r: torch.Tensor, *, gamma: float = 0.8,
                  pose_weight: float = 1.0, flow_weight: float = 0.1) -> tuple[torch.Tensor, dict[str, float]]:
    """Scalar loss over all inner iterations: sum_i gamma^(n-1-i) (pose_weight L_pose + flow_weight L_flow),
    each a batch mean. ``poses[i]`` is the pose after iteration i, ``revisions[i]`` its (tgt_r2i, tgt_i2r)."""
    if len(poses) != len(revisions) or not poses:
        raise ValueError(f"sequence_loss: need one revision per pose, got {len(poses)} poses and {len(revisions)} revisions")
    total = 0.0
    pose_terms, flow_terms = [], []
    for w, G, (t_r2i, t_i2r) in zip(iteration_weights(len(poses), gamma), poses, revisions):
        lp = pose_loss(G, G_gt, symmetries).mean()
        lf = flow_loss(t_r2i, t_i2r, gt_r2i, gt_i2r, mask_r2i, mask_i2r).mean()
        total = total + w * (pose_weight * lp.to(torch.float64) + flow_weight * lf.to(torch.float64))
        pose_terms.append(float(lp.detach()))
        flow_terms.append(float(lf.detach()))
    return total, {"pose_loss": pose_terms[-1], "flow_loss": flow_terms[-1], "pose_loss_first": pose_terms[0]}
