"""Correlation pyramids between two feature maps, as in RAFT and CIR.

The volume is ``scale * <f1(p), f2(q)>`` for every pixel p of fmap1 and q of
fmap2; level l average-pools the q dimensions l times (2x2, stride 2, floor).
A lookup at coords (pixel (x, y) in fmap2's level-0 grid) samples, per level,
the (2r+1)^2 window ``coords / 2^l + (ox, oy)`` bilinearly (zeros outside),
and stacks levels (level 0 first) with channel ``(ox+r)(2r+1) + (oy+r)``
inside each level. Gradients reach both feature maps, never the coordinates.

``mode="all_pairs"`` builds the (H1 W1) x (H2 W2) volume once (fast repeated
lookups); ``mode="on_the_fly"`` pools fmap2 instead (correlation is linear in
f2) and takes the dot products at lookup time, without the volume.
"""
from __future__ import annotations


import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from ._backend import (as_numpy, check_finite, check_same, check_tensor, empty_huge, native_module, num_threads,
                       resolve_backend)
from .sampling import grid_sample_pixels

MODES = ("all_pairs", "on_the_fly")


def window_offsets(radius: int, dtype: torch.dtype, device) -> torch.Tensor:
    """(2r+1, 2r+1, 2) offsets (ox, oy) indexed [ox + r, oy + r]: x offset outer."""
    d = torch.arange(-radius, radius + 1, dtype=dtype, device=device)
    ox, oy = torch.meshgrid(d, d, indexing="ij")
    return torch.stack([ox, oy], dim=-1)


def _lookup_torch(levels: list[torch.Tensor], coords: torch.Tensor, radius: int) -> torch.Tensor:
    """Reference lookup in an all-pairs pyramid; levels[l] is (B*H1*W1, 1, H_l, W_l)."""
    B, H1, W1, _ = coords.shape
    K = 2 * radius + 1
    delta = window_offsets(radius, coords.dtype, coords.device).view(1, K, K, 2)
    out = []
    for l, vol in enumerate(levels):
        centre = coords.reshape(B * H1 * W1, 1, 1, 2) / 2**l
        taps = grid_sample_pixels(vol, centre + delta)  # (BP, 1, K, K)
        out.append(taps.view(B, H1, W1, K * K).permute(0, 3, 1, 2))
    return torch.cat(out, dim=1)


class _WindowsNative(torch.autograd.Function):
    """Native window lookup, from the all-pairs volume levels when given, else on the fly.

    Either way the backward never forms the dense (H1 W1) x (H2 W2) gradient
    of a volume: level l of the volume is scale * <f1(p), pool^l(f2)(q)>, so
    the gradients w.r.t. f1 and the pooled f2 follow from the looked-up
    windows alone.
    """

    @staticmethod
    def forward(ctx, coords, radius, scale, volume_levels, f1_cl, *f2_cl):
        # f1_cl: (B, P, C); f2_cl[l]: (B, H_l, W_l, C) channels-last for contiguous dot products
        B, H1, W1, _ = coords.shape
        K = 2 * radius + 1
        coords = coords.detach().contiguous()
        # a fresh output of tens of MB faults in page by page on first write; huge pages fault 512x less.
        # The kernels write channels-last (each pixel's taps together), the layout the next convolution reads.
        out_cl = empty_huge((B, H1, W1, len(f2_cl) * K * K), coords)
        out = out_cl.permute(0, 3, 1, 2)
        if volume_levels:
            arrays = [as_numpy(v.view(v.shape[0], v.shape[-2], v.shape[-1])) for v in volume_levels]
            native_module().corr_lookup_forward(
                levels=arrays, coords=as_numpy(coords), out=out_cl.numpy(), radius=radius, threads=num_threads()
            )
        else:
            native_module().corr_otf_forward(
                fmap1=as_numpy(f1_cl), fmap2_levels=[as_numpy(f) for f in f2_cl], coords=as_numpy(coords),
                out=out_cl.numpy(), radius=radius, scale=scale, threads=num_threads(),
            )
        ctx.save_for_backward(coords, f1_cl, *f2_cl)
        ctx.radius, ctx.scale = radius, scale
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        coords, f1_cl, *f2_cl = ctx.saved_tensors
        g1 = torch.zeros_like(f1_cl)
        g2 = [torch.zeros_like(f) for f in f2_cl]
        native_module().corr_otf_backward(
            fmap1=as_numpy(f1_cl), fmap2_levels=[as_numpy(f) for f in f2_cl], coords=as_numpy(coords),
            grad_out=as_numpy(grad_out), grad_fmap1=g1.numpy(), grad_fmap2_levels=[g.numpy() for g in g2],
            radius=ctx.radius, scale=ctx.scale, threads=num_threads(),
        )
        return (None, None, None, None, g1, *g2)


def _new_empty(shape: tuple, like: torch.Tensor) -> torch.Tensor:
    return like.new_empty(shape)


def _pooled_levels(x: torch.Tensor, num_levels: int, empty=_new_empty) -> list[torch.Tensor]:
    levels = [x]
    for _ in range(num_levels - 1):
        levels.append(_halve(levels[-1], empty))
    return levels


HALVE_CHUNK = 4096  # maps per step


def _halve(x: torch.Tensor, empty=_new_empty) -> torch.Tensor:
    # 2x2 average pooling (stride 2, odd edges dropped), 1.6-3x faster than F.avg_pool2d on the
    # one-channel volume levels (its CPU kernel is slow for C=1). It adds the four cells in
    # avg_pool2d's order, ((x00 + x01) + x10) + x11, so its values are avg_pool2d's to the bit.
    h, w = x.shape[-2] // 2, x.shape[-1] // 2
    x = x[..., : 2 * h, : 2 * w]
    if x.requires_grad and torch.is_grad_enabled():
        return (x[..., 0::2, 0::2] + x[..., 0::2, 1::2] + x[..., 1::2, 0::2] + x[..., 1::2, 1::2]) * 0.25
    flat = x.reshape(-1, 2 * h, 2 * w)
    out = empty((flat.shape[0], h, w), x)
    for s in range(0, flat.shape[0], HALVE_CHUNK):  # in chunks: the strided reads stay in cache
        part, o = flat[s:s + HALVE_CHUNK], out[s:s + HALVE_CHUNK]
        torch.add(part[:, 0::2, 0::2], part[:, 0::2, 1::2], out=o)
        o.add_(part[:, 1::2, 0::2]).add_(part[:, 1::2, 1::2]).mul_(0.25)
    return out.reshape(*x.shape[:-2], h, w)


def _otf_torch_forward(f1, f2_levels, coords, radius, scale):
    B, H1, W1, _ = coords.shape
    K = 2 * radius + 1
    delta = window_offsets(radius, coords.dtype, coords.device).view(K * K, 2)
    out = f1.new_empty(B, len(f2_levels) * K * K, H1, W1)
    for l, f2 in enumerate(f2_levels):
        centre = coords / 2**l
        for k in range(K * K):
            sampled = grid_sample_pixels(f2, centre + delta[k])  # (B, C, H1, W1)
            out[:, l * K * K + k] = scale * (f1 * sampled).sum(1)
    return out


class _OnTheFlyTorch(torch.autograd.Function):
    """Torch twin of the on-the-fly lookup; recomputes in backward to keep memory flat."""

    @staticmethod
    def forward(ctx, coords, radius, scale, f1, *f2_levels):
        coords = coords.detach()
        ctx.save_for_backward(coords, f1, *f2_levels)
        ctx.radius, ctx.scale = radius, scale
        return _otf_torch_forward(f1, f2_levels, coords, radius, scale)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        coords, f1, *f2_levels = ctx.saved_tensors
        radius, scale = ctx.radius, ctx.scale
        K = 2 * radius + 1
        delta = window_offsets(radius, coords.dtype, coords.device).view(K * K, 2)
        g1 = torch.zeros_like(f1)
        g2 = [torch.zeros_like(f) for f in f2_levels]
        for l, f2 in enumerate(f2_levels):
            centre = coords / 2**l
            for k in range(K * K):
                with torch.enable_grad():
                    f1_ = f1.detach().requires_grad_(True)
                    f2_ = f2.detach().requires_grad_(True)
                    val = scale * (f1_ * grid_sample_pixels(f2_, centre + delta[k])).sum(1)
                    a, b = torch.autograd.grad(val, (f1_, f2_), grad_out[:, l * K * K + k])
                g1 += a
                g2[l] += b
        return (None, None, None, g1, *g2)


class CorrPyramid:
    """Multi-level correlation between ``fmap1`` (B, C, H1, W1) and ``fmap2`` (B, C, H2, W2).

    Call it with coords (B, H1, W1, 2) to get (B, num_levels * (2r+1)^2, H1, W1).
    """

    def __init__(
        self,
        fmap1: torch.Tensor,
        fmap2: torch.Tensor,
        num_levels: int = 4,
        radius: int = 3,
        scale: float = 1.0 / 16,
        mode: str = "all_pairs",
        backend: str = "auto",
    ) -> None:
        op = "CorrPyramid"
        check_tensor(op, "fmap1", fmap1, (None, None, None, None), ("B", "C", "H1", "W1"))
        check_tensor(op, "fmap2", fmap2, (fmap1.shape[0], fmap1.shape[1], None, None), ("B", "C", "H2", "W2"))
        check_same(op, {"fmap1": fmap1, "fmap2": fmap2})
        if mode not in MODES:
            raise ValueError(f"{op}: mode must be one of {MODES}, got {mode!r}")
        if not isinstance(num_levels, int) or num_levels < 1:
            raise ValueError(f"{op}: num_levels must be a positive int, got {num_levels!r}")
        if not isinstance(radius, int) or not 0 <= radius <= 16:
            raise ValueError(f"{op}: radius must be an int in [0, 16], got {radius!r}")
        H2, W2 = fmap2.shape[-2:]
        if (H2 >> (num_levels - 1)) < 2 or (W2 >> (num_levels - 1)) < 2:
            raise ValueError(
                f"{op}: fmap2 of {H2}x{W2} is too small for num_levels={num_levels} "
                f"(the coarsest level must be at least 2x2)"
            )
        self.num_levels, self.radius, self.scale, self.mode = num_levels, radius, float(scale), mode
        self.backend = resolve_backend(backend, op, (fmap1, fmap2))
        self.batch, self.height, self.width = fmap1.shape[0], fmap1.shape[2], fmap1.shape[3]
        self.dtype, self.device = fmap1.dtype, fmap1.device
        B, C, H1, W1 = fmap1.shape
        f2_levels = _pooled_levels(fmap2, num_levels)
        if self.backend == "native":
            # channels-last copies make every dot product over C contiguous
            self._f1 = fmap1.permute(0, 2, 3, 1).reshape(B, H1 * W1, C).contiguous()
            self._f2_levels = [f.permute(0, 2, 3, 1).contiguous() for f in f2_levels]
        else:
            self._f1, self._f2_levels = fmap1, f2_levels
        self.volume_levels: list[torch.Tensor] = []
        if mode == "all_pairs":
            f1s = fmap1.reshape(B, C, H1 * W1).transpose(1, 2) * self.scale
            if self.backend == "native":  # gradients go through the windows, not the volume
                with torch.no_grad():
                    volume = torch.matmul(f1s, fmap2.reshape(B, C, H2 * W2),
                                          out=empty_huge((B, H1 * W1, H2 * W2), f1s))
                empty = empty_huge
            else:
                volume, empty = torch.matmul(f1s, fmap2.reshape(B, C, H2 * W2)), _new_empty
            self.volume_levels = _pooled_levels(volume.reshape(B * H1 * W1, 1, H2, W2), num_levels, empty)

    @property
    def channels(self) -> int:
        return self.num_levels * (2 * self.radius + 1) ** 2

    def __call__(self, coords: torch.Tensor) -> torch.Tensor:
        op = "CorrPyramid"
        check_tensor(op, "coords", coords, (self.batch, self.height, self.width, 2), ("B", "H1", "W1", "2"))
        if coords.dtype != self.dtype or coords.device != self.device:
            raise TypeError(
                f"{op}: coords must be {self.dtype} on {self.device} like the feature maps, "
                f"got {coords.dtype} on {coords.device}"
            )
        check_finite(op, "coords", coords)
        coords = coords.detach()
        if self.backend == "torch":
            if self.mode == "all_pairs":
                return _lookup_torch(self.volume_levels, coords, self.radius)
            return _OnTheFlyTorch.apply(coords, self.radius, self.scale, self._f1, *self._f2_levels)
        return _WindowsNative.apply(coords, self.radius, self.scale, self.volume_levels, self._f1, *self._f2_levels)
