"""Bilinear sampling of feature or depth maps at pixel coordinates.

Pixel centres sit at integer coordinates and samples outside the map read 0:
the rule of ``grid_sample(..., align_corners=True, padding_mode="zeros")``.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from ._backend import as_numpy, check_finite, check_same, check_tensor, native_module, num_threads, resolve_backend


def grid_sample_pixels(image: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Torch reference: image (B, C, H, W) sampled at pixel coords (B, H', W', 2)."""
    H, W = image.shape[-2:]
    scale = torch.tensor([2.0 / (W - 1), 2.0 / (H - 1)], dtype=coords.dtype, device=coords.device)
    return F.grid_sample(image, coords * scale - 1, mode="bilinear", padding_mode="zeros", align_corners=True)


class _BilinearNative(torch.autograd.Function):
    @staticmethod
    def forward(ctx, image: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        image, coords = image.contiguous(), coords.contiguous()
        B, C = image.shape[:2]
        out = image.new_empty(B, C, coords.shape[1], coords.shape[2])
        bad = native_module().bilinear_forward(
            image=as_numpy(image), coords=as_numpy(coords), out=out.numpy(), threads=num_threads()
        )
        if bad:
            raise ValueError(f"bilinear_sample: coords contains {bad} NaN or infinite values")
        ctx.save_for_backward(image, coords)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: torch.Tensor):
        image, coords = ctx.saved_tensors
        need_image, need_coords = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        g_image = torch.empty_like(image) if need_image else None  # overwritten by the kernel
        g_coords = torch.empty_like(coords) if need_coords else None
        native_module().bilinear_backward(
            image=as_numpy(image), coords=as_numpy(coords), grad_out=as_numpy(grad_out),
            grad_image=g_image.numpy() if need_image else None, grad_coords=g_coords.numpy() if need_coords else None,
            threads=num_threads(),
        )
        return g_image, g_coords


def bilinear_sample(image: torch.Tensor, coords: torch.Tensor, backend: str = "auto") -> torch.Tensor:
    """Sample ``image`` (B, C, H, W) at pixel coordinates ``coords`` (B, H', W', 2) = (x, y).

    Returns (B, C, H', W'). Differentiable w.r.t. both inputs. Coordinates
    outside the map give 0 (partially outside: the inside corners only).
    """
    op = "bilinear_sample"
    check_tensor(op, "image", image, (None, None, None, None), ("B", "C", "H", "W"))
    check_tensor(op, "coords", coords, (image.shape[0], None, None, 2), ("B", "H'", "W'", "2"))
    check_same(op, {"image": image, "coords": coords})
    if image.shape[2] < 2 or image.shape[3] < 2:
        raise ValueError(f"{op}: image must be at least 2x2 pixels, got {tuple(image.shape[2:])}")
    if resolve_backend(backend, op, (image, coords)) == "native":
        return _BilinearNative.apply(image, coords)  # checks finiteness inside the kernel, for free
    check_finite(op, "coords", coords)
    return grid_sample_pixels(image, coords)
