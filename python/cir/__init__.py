"""cir: 6D object pose refinement by Coupled Iterative Refinement.

Poses are 4x4 object-to-camera matrices in metres, OpenCV camera convention
(x right, y down, z forward). Twists are (v, w), translation first, and updates
are applied on the left: G <- exp(delta) @ G.
"""
from __future__ import annotations

__version__ = "0.1.0"

# Everything loads on first use, so `import cir` stays fast, needs no GL, and the commands that need
# no torch (`cir synth`) do not pay for importing it.
_SUBMODULES = ("geometry", "ops")
_LAZY = {
    "Refiner": ("cir.refine.refiner", "Refiner"),
    "Objects": ("cir.data.objects", "Objects"),
    "Detection": ("cir.data.detections", "Detection"),
    "Estimator": ("cir.estimate.estimator", "Estimator"),
    "Tracker": ("cir.track.tracker", "Tracker"),
}


def __getattr__(name: str):
    import importlib

    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    if name in _LAZY:
        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'cir' has no attribute {name!r}")


__all__ = ["geometry", "ops", "Refiner", "Objects", "Detection", "Estimator", "Tracker", "__version__"]


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
