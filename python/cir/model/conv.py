"""Convolutions with faster inference paths on the CPU: NNPACK's Winograd transform, and bfloat16.

Most of the refiner's time is 3x3 convolutions on small maps (the GRU gates, the heads,
the encoders). oneDNN, torch's CPU default, convolves them directly; NNPACK's Winograd
transform needs several times fewer multiplies for a 3x3 kernel; on this project's CPU it
runs a revise's convolutions in about 0.77x the time (0.68x for the GRU's z and r,
``benchmarks/bench_conv.py``). Its results differ from the direct convolution's in float32
rounding (about 1e-5 of the output's scale, 10x the direct one's), so it is used only
where the caller asks for it, inside :func:`winograd`, and never where gradients are
recorded: training, and every gradient test, see the direct convolution.

torch creates NNPACK's thread pool once, at the first call, with ``torch.get_num_threads()``
threads. A later call under another thread count, or in a process forked after that first
call (whose pool has no threads), falls back to the direct convolution, so NNPACK never runs
with threads the caller did not ask for.

Inside :func:`reduced_precision`, convolutions at inference run on bfloat16 copies of their
input, weight and bias through oneDNN (float32 accumulation), and come back as float32: on CPUs
with bfloat16 dot-product instructions (AVX512-BF16, AMX) about half the time of the float32
convolution. Everything between convolutions (the GRU's gates, the hidden state, the heads'
outputs) stays float32. It rounds each convolution's inputs and output to 8 significant bits,
so it is a different trade-off, to be measured for recall, not a rounding detail.
"""
from __future__ import annotations

import contextlib
import contextvars
import functools
import os
from typing import Iterator, Optional

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.modules.utils import _pair

_ENABLED: contextvars.ContextVar[bool] = contextvars.ContextVar("cir_winograd", default=False)
_REDUCED: contextvars.ContextVar[Optional[torch.dtype]] = contextvars.ContextVar("cir_reduced", default=None)
PRECISIONS = {"float32": None, "bfloat16": torch.bfloat16}
# (pid, thread count) of NNPACK's first use in this process: its thread pool is fixed from then on
_POOL: Optional[tuple[int, int]] = None
MIN_OUT_CHANNELS = 16  # below this (the heads' 3-channel outputs) NNPACK is no faster


@functools.lru_cache(maxsize=None)
def winograd_available() -> bool:
    """Whether this torch build has NNPACK and it runs on this CPU (the check also initialises it)."""
    try:
        return bool(torch._nnpack_available())
    except (AttributeError, RuntimeError):
        return False


@contextlib.contextmanager
def winograd(enabled: bool = True) -> Iterator[bool]:
    """Within the block, eligible convolutions of :class:`Conv2d` and :func:`conv2d` use NNPACK.

    Eligible: CPU float32 4-D channels-first input, a 3x3 kernel with stride 1, padding 1, no dilation or groups,
    at least ``MIN_OUT_CHANNELS`` outputs, and no gradient recorded. Yields whether NNPACK is on.
    """
    if not isinstance(enabled, bool):
        raise TypeError(f"winograd: enabled must be a bool, got {type(enabled).__name__}")
    token = _ENABLED.set(enabled and winograd_available())
    try:
        yield _ENABLED.get()
    finally:
        _ENABLED.reset(token)


def bfloat16_native() -> bool:
    """Whether this CPU has bfloat16 dot-product instructions (elsewhere oneDNN emulates them, slower
    than float32)."""
    return _cpu_has("avx512_bf16") or _cpu_has("amx_bf16")


@functools.lru_cache(maxsize=None)
def _cpu_has(flag: str) -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return flag in line.split()
    except OSError:
        pass
    return False


@contextlib.contextmanager
def reduced_precision(precision: str = "bfloat16") -> Iterator[Optional[torch.dtype]]:
    """Within the block, inference convolutions of :class:`Conv2d` and :func:`conv2d` run in
    ``precision`` (``"bfloat16"``, or ``"float32"`` for none): CPU float32 input and weight, no
    gradient recorded. Yields the dtype they run in (None: float32 as usual)."""
    if precision not in PRECISIONS:
        raise ValueError(f"reduced_precision: precision must be one of {sorted(PRECISIONS)}, got {precision!r}")
    token = _REDUCED.set(PRECISIONS[precision])
    try:
        yield _REDUCED.get()
    finally:
        _REDUCED.reset(token)


def _reduced(x: torch.Tensor, weight: torch.Tensor) -> Optional[torch.dtype]:
    dtype = _REDUCED.get()
    if dtype is None or x.device.type != "cpu" or x.dtype != torch.float32 or weight.dtype != torch.float32:
        return None
    if torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad):
        return None
    return dtype


def winograd_usable() -> bool:
    """Whether NNPACK would run here now: available, and its pool (if started) has this process's
    current thread count."""
    return winograd_available() and _POOL in (None, _here())


def _here() -> tuple[int, int]:
    return os.getpid(), torch.get_num_threads()


def _pool_matches() -> bool:
    global _POOL
    if _POOL is None:
        _POOL = _here()
    return _POOL == _here()


def _eligible(x: torch.Tensor, weight: torch.Tensor, stride, padding, dilation, groups) -> bool:
    if not _ENABLED.get() or x.device.type != "cpu" or x.dtype != torch.float32 or x.dim() != 4:
        return False
    if not x.is_contiguous():  # channels-last input stays with oneDNN, which convolves it in place
        return False
    if torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad):
        return False
    if weight.dtype != torch.float32 or tuple(weight.shape[2:]) != (3, 3) or weight.shape[0] < MIN_OUT_CHANNELS:
        return False
    if _pair(stride) != (1, 1) or _pair(padding) != (1, 1) or _pair(dilation) != (1, 1) or groups != 1:
        return False
    return x.numel() > 0 and _pool_matches()


def conv2d(x: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor] = None, stride=1, padding=0,
           dilation=1, groups: int = 1) -> torch.Tensor:
    """``torch.nn.functional.conv2d``, in reduced precision where :func:`reduced_precision` asks for it,
    else through NNPACK where :func:`winograd` allows it (output channels-first)."""
    low = _reduced(x, weight)
    if low is not None:
        b = None if bias is None else bias.to(low)
        return F.conv2d(x.to(low), weight.to(low), b, stride, padding, dilation, groups).to(torch.float32)
    if _eligible(x, weight, stride, padding, dilation, groups):
        b = None if bias is None else bias.contiguous()
        return torch._nnpack_spatial_convolution(x, weight.contiguous(), b, [1, 1])
    return F.conv2d(x, weight, bias, stride, padding, dilation, groups)


class Conv2d(nn.Conv2d):
    """``torch.nn.Conv2d`` (same parameters and state-dict keys) that runs through :func:`conv2d`."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.padding_mode != "zeros" or isinstance(self.padding, str):
            return super().forward(x)
        return conv2d(x, self.weight, self.bias, self.stride, self.padding, self.dilation, self.groups)
