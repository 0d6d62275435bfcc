"""SE(3) exponential, logarithm and inverse on batched 4x4 matrices.

Twists are (v, w): translation part first, rotation part second. A pose update
is applied on the left, G <- se3_exp(delta) @ G. All functions take any number
of leading dimensions and are differentiable with torch autograd.

Small angles use Taylor series (no division by ~0); angles near pi go through
a quaternion (Shepperd's method), which stays accurate where the classic
(R - R^T) / (2 sin(theta)) formula loses all its digits.
"""
from __future__ import annotations

import torch

# Below this angle the closed forms lose precision to cancellation; the series
# are exact to double precision there (truncation error < theta^8 / 4e7).
SMALL_ANGLE = 0.1


def hat(w: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrix [w]x of (..., 3) vectors, so that hat(w) @ x = w x x."""
    wx, wy, wz = w.unbind(-1)
    o = torch.zeros_like(wx)
    return torch.stack([o, -wz, wy, wz, o, -wx, -wy, wx, o], dim=-1).reshape(*w.shape[:-1], 3, 3)


def vee(W: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`hat` (uses the antisymmetric part of W)."""
    return 0.5 * torch.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]], dim=-1
    )


def _exp_coefficients(theta2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A = sin(t)/t, B = (1-cos(t))/t^2, C = (t-sin(t))/t^3 as functions of t^2."""
    small = theta2 < SMALL_ANGLE**2
    t2s = torch.where(small, theta2, torch.zeros_like(theta2))
    a_s = 1 - t2s / 6 * (1 - t2s / 20 * (1 - t2s / 42))
    b_s = 0.5 * (1 - t2s / 12 * (1 - t2s / 30 * (1 - t2s / 56)))
    c_s = (1 - t2s / 20 * (1 - t2s / 42 * (1 - t2s / 72))) / 6
    t2l = torch.where(small, torch.ones_like(theta2), theta2)
    t = torch.sqrt(t2l)
    s, c = torch.sin(t), torch.cos(t)
    a_l = s / t
    b_l = (1 - c) / t2l
    c_l = (t - s) / (t2l * t)
    return torch.where(small, a_s, a_l), torch.where(small, b_s, b_l), torch.where(small, c_s, c_l)


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) from rotation vectors (..., 3) (Rodrigues)."""
    a, b, _ = _exp_coefficients((w * w).sum(-1))
    W = hat(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(W.shape)
    return eye + a[..., None, None] * W + b[..., None, None] * (W @ W)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """4x4 rigid transforms (..., 4, 4) from twists (..., 6) = (v, w)."""
    if xi.shape[-1] != 6:
        raise ValueError(f"se3_exp: expected twists of shape (..., 6), got {tuple(xi.shape)}")
    v, w = xi[..., :3], xi[..., 3:]
    a, b, c = _exp_coefficients((w * w).sum(-1))
    W = hat(w)
    WW = W @ W
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand(W.shape)
    R = eye + a[..., None, None] * W + b[..., None, None] * WW
    V = eye + b[..., None, None] * W + c[..., None, None] * WW
    t = (V @ v[..., None])[..., 0]
    return _compose_Rt(R, t)


def _compose_Rt(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    bottom = torch.zeros(*R.shape[:-2], 1, 4, dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1
    return torch.cat([torch.cat([R, t[..., None]], dim=-1), bottom], dim=-2)


def pose_from_Rt(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """4x4 poses from rotations (..., 3, 3) and translations (..., 3)."""
    return _compose_Rt(R, t)


def se3_inv(G: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms (..., 4, 4): [R^T, -R^T t]."""
    _check_pose_shape(G, "se3_inv")
    Rt = G[..., :3, :3].transpose(-1, -2)
    return _compose_Rt(Rt, -(Rt @ G[..., :3, 3:])[..., 0])


def _quaternion_from_matrix(R: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (..., 4) = (x, y, z, w) with w >= 0, by Shepperd's method.

    All four candidate formulas are evaluated and the best-conditioned one (the
    largest of trace, R00, R11, R22) is selected per element.
    """
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = r00 + r11 + r22
    d21, d12 = R[..., 2, 1], R[..., 1, 2]
    d02, d20 = R[..., 0, 2], R[..., 2, 0]
    d10, d01 = R[..., 1, 0], R[..., 0, 1]
    cands = torch.stack([tr, r00, r11, r22], dim=-1)
    choice = cands.argmax(-1)
    one = torch.ones_like(tr)
    # s = 2 * (largest quaternion component); clamp keeps sqrt differentiable in unused branches
    s0 = torch.sqrt(torch.clamp(one + tr, min=1e-12)) * 2
    s1 = torch.sqrt(torch.clamp(one + r00 - r11 - r22, min=1e-12)) * 2
    s2 = torch.sqrt(torch.clamp(one + r11 - r00 - r22, min=1e-12)) * 2
    s3 = torch.sqrt(torch.clamp(one + r22 - r00 - r11, min=1e-12)) * 2
    q0 = torch.stack([(d21 - d12) / s0, (d02 - d20) / s0, (d10 - d01) / s0, 0.25 * s0], -1)
    q1 = torch.stack([0.25 * s1, (d01 + d10) / s1, (d02 + d20) / s1, (d21 - d12) / s1], -1)
    q2 = torch.stack([(d01 + d10) / s2, 0.25 * s2, (d12 + d21) / s2, (d02 - d20) / s2], -1)
    q3 = torch.stack([(d02 + d20) / s3, (d12 + d21) / s3, 0.25 * s3, (d10 - d01) / s3], -1)
    q = torch.stack([q0, q1, q2, q3], dim=-2)
    q = torch.gather(q, -2, choice[..., None, None].expand(*choice.shape, 1, 4))[..., 0, :]
    q = q * torch.where(q[..., 3:] < 0, -1.0, 1.0)
    return q / q.norm(dim=-1, keepdim=True)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation vectors (..., 3), with angle in [0, pi], of rotation matrices (..., 3, 3)."""
    q = _quaternion_from_matrix(R)
    xyz, w = q[..., :3], q[..., 3]
    n2 = (xyz * xyz).sum(-1)
    small = n2 < 1e-8
    n = torch.sqrt(torch.where(small, torch.ones_like(n2), n2))
    # theta = 2 atan2(n, w); the factor theta / n -> 2 / w (1 - n^2 / (3 w^2)) as n -> 0
    ws = torch.where(small, w, torch.ones_like(w))
    factor_small = 2 / ws * (1 - n2 / (3 * ws * ws))
    factor = torch.where(small, factor_small, 2 * torch.atan2(n, w) / n)
    return factor[..., None] * xyz


def se3_log(G: torch.Tensor) -> torch.Tensor:
    """Twists (..., 6) = (v, w) of rigid transforms (..., 4, 4); inverse of :func:`se3_exp`."""
    _check_pose_shape(G, "se3_log")
    w = so3_log(G[..., :3, :3])
    theta2 = (w * w).sum(-1)
    small = theta2 < SMALL_ANGLE**2
    # V^-1 = I - W/2 + D W^2, D = (1 - A / (2 B)) / theta^2
    t2s = torch.where(small, theta2, torch.zeros_like(theta2))
    d_s = (1 + t2s / 60 * (1 + t2s / 42 * (1 + t2s / 40))) / 12
    t2l = torch.where(small, torch.ones_like(theta2), theta2)
    t = torch.sqrt(t2l)
    d_l = (1 - t * torch.sin(t) / (2 * (1 - torch.cos(t)))) / t2l
    d = torch.where(small, d_s, d_l)
    W = hat(w)
    eye = torch.eye(3, dtype=G.dtype, device=G.device).expand(W.shape)
    Vinv = eye - 0.5 * W + d[..., None, None] * (W @ W)
    v = (Vinv @ G[..., :3, 3:])[..., 0]
    return torch.cat([v, w], dim=-1)


def transform_points(G: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """Apply poses (..., 4, 4) to points (..., 3): R X + t (leading dims broadcast)."""
    return (G[..., :3, :3] @ X[..., None])[..., 0] + G[..., :3, 3]


def rotation_angle(R: torch.Tensor) -> torch.Tensor:
    """Rotation angle in [0, pi] of rotation matrices (..., 3, 3)."""
    return so3_log(R).norm(dim=-1)


def _check_pose_shape(G: torch.Tensor, name: str) -> None:
    if G.shape[-2:] != (4, 4):
        raise ValueError(f"{name}: expected poses of shape (..., 4, 4), got {tuple(G.shape)}")


__all__ = [
    "hat", "vee", "so3_exp", "so3_log", "se3_exp", "se3_log", "se3_inv",
    "pose_from_Rt", "transform_points", "rotation_angle", "SMALL_ANGLE",
]
