"""Gradient clipping inside the backward pass, on the inputs of the GRU.

The paper (appendix, "Gradient Clipping") needs it once depth is a variable of
the solver: without it training diverges to NaN. As in the released code, a
gradient entry larger than the limit in magnitude, or NaN, is dropped (set to
0) rather than scaled; ``mode="clamp"`` clamps it to the limit instead.
The forward pass is the identity.
"""
from __future__ import annotations

import torch
from torch import nn

MODES = ("zero", "clamp")


class _ClipGrad(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, limit: float, clamp: bool) -> torch.Tensor:
        ctx.limit, ctx.clamp = limit, clamp
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        bad = torch.isnan(grad)
        if ctx.clamp:
            grad = grad.clamp(-ctx.limit, ctx.limit)
        else:
            bad = bad | (grad.abs() > ctx.limit)
        return torch.where(bad, torch.zeros_like(grad), grad), None, None


class GradientClip(nn.Module):
    """Identity forward; backward drops (or clamps) gradient entries beyond ``limit``."""

    def __init__(self, limit: float = 0.01, mode: str = "zero") -> None:
        super().__init__()
        if not limit > 0:
            raise ValueError(f"GradientClip: limit must be > 0, got {limit!r}")
        if mode not in MODES:
            raise ValueError(f"GradientClip: mode must be one of {MODES}, got {mode!r}")
        self.limit, self.mode = float(limit), mode

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not torch.is_grad_enabled() or not x.requires_grad:
            return x
        return _ClipGrad.apply(x, self.limit, self.mode == "clamp")

    def extra_repr(self) -> str:
        return f"limit={self.limit}, mode={self.mode!r}"
