"""Backend selection and input checks shared by the ops.

``backend="auto"`` uses the C++ kernels (``cir._native``) for CPU tensors when
the extension is built, and the pure-PyTorch twins otherwise (always for CUDA
tensors). The twins are the reference implementation.
"""
from __future__ import annotations

import warnings
from typing import Optional, Sequence

import torch

try:  # the extension is optional: a source checkout without a build still works
    from .. import _native  # type: ignore[attr-defined]

    NATIVE_IMPORT_ERROR: Optional[BaseException] = None
except ImportError as exc:  # pragma: no cover - exercised in a subprocess test
    _native = None
    NATIVE_IMPORT_ERROR = exc

BACKENDS = ("auto", "native", "torch")
FLOAT_DTYPES = (torch.float32, torch.float64)
_warned_fallback = False


def backends() -> dict[str, bool]:
    """Which backends exist in this installation: ``{"native": bool, "torch": True}``."""
    return {"native": _native is not None, "torch": True}


def native_module():
    """The compiled extension module; raises RuntimeError when it is not built."""
    if _native is None:
        raise RuntimeError(
            f"cir's native extension is not available ({NATIVE_IMPORT_ERROR}); "
            "reinstall with `pip install -e .` to build it, or use backend='torch'"
        )
    return _native


def empty_huge(shape: Sequence[int], like: torch.Tensor) -> torch.Tensor:
    """``torch.empty`` with ``like``'s dtype and device; on the CPU with the native extension built,
    backed by transparent huge pages where Linux allows it (``cir._native.advise_huge_pages``).

    For the native correlation volume: its first write faults 512x fewer pages, and its lookups
    miss the TLB less. The values are those of any tensor; only the page size differs.
    """
    t = torch.empty(tuple(shape), dtype=like.dtype, device=like.device)
    if _native is not None and t.device.type == "cpu" and t.numel() > 0:
        _native.advise_huge_pages(t.numpy())
    return t


def num_threads() -> int:
    """Thread count for native kernels: follows torch.get_num_threads()."""
    return max(1, torch.get_num_threads())


def resolve_backend(backend: str, op: str, tensors: Sequence[torch.Tensor]) -> str:
    """Turn ``backend`` into "native" or "torch" for these tensors."""
    global _warned_fallback
    if backend not in BACKENDS:
        raise ValueError(f"{op}: backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "torch":
        return "torch"
    devices = {t.device.type for t in tensors if t is not None}
    on_cpu = devices <= {"cpu"}
    if backend == "native":
        if not on_cpu:
            raise ValueError(
                f"{op}: backend='native' runs on CPU tensors only, got tensors on {sorted(devices)}; "
                "use backend='torch' or 'auto' for GPU tensors"
            )
        native_module()
        return "native"
    if not on_cpu:
        return "torch"
    if _native is None:
        if not _warned_fallback:
            warnings.warn(
                f"cir native extension not available ({NATIVE_IMPORT_ERROR}); using the PyTorch kernels",
                RuntimeWarning,
                stacklevel=3,
            )
            _warned_fallback = True
        return "torch"
    return "native"


def check_tensor(
    op: str,
    name: str,
    t: object,
    shape: Sequence[Optional[int]],
    dims: Sequence[str],
) -> torch.Tensor:
    """Checks type, rank, float dtype and the fixed sizes of ``shape`` (None = any)."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{op}: {name} must be a torch.Tensor, got {type(t).__name__}")
    want = "(" + ", ".join(dims) + ")"
    if t.dim() != len(shape):
        raise ValueError(f"{op}: {name} must have shape {want}, got {tuple(t.shape)}")
    for i, (size, expected) in enumerate(zip(t.shape, shape)):
        if expected is not None and size != expected:
            raise ValueError(f"{op}: {name} must have shape {want} with {dims[i]}={expected}, got {tuple(t.shape)}")
    if t.dtype not in FLOAT_DTYPES:
        raise TypeError(f"{op}: {name} must be float32 or float64, got {t.dtype}")
    return t


def check_same(op: str, named: dict[str, torch.Tensor]) -> None:
    """All tensors share one dtype and one device."""
    items = [(n, t) for n, t in named.items() if t is not None]
    n0, t0 = items[0]
    for n, t in items[1:]:
        if t.dtype != t0.dtype:
            raise TypeError(f"{op}: {n} has dtype {t.dtype} but {n0} has {t0.dtype}; pass one dtype")
        if t.device != t0.device:
            raise ValueError(f"{op}: {n} is on {t.device} but {n0} is on {t0.device}; pass one device")


def check_finite(op: str, name: str, t: torch.Tensor) -> None:
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{op}: {name} contains NaN or infinite values")


def as_numpy(t: torch.Tensor):
    """A C-contiguous numpy view (copying only when the tensor is not contiguous)."""
    return t.detach().contiguous().numpy()
