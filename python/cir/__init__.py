"""cir: 6D object pose refinement by Coupled Iterative Refinement.

Poses are 4x4 object-to-camera matrices in metres, OpenCV camera convention
(x right, y down, z forward). Twists are (v, w), translation first, and updates
are applied on the left: G <- exp(delta) @ G.
"""
from __future__ import annotations

__version__ = "0.1.0"

from . import geometry, ops  # noqa: F401  (light imports; rendering and data load lazily)

# Heavier entry points load on first use, so `import cir` stays fast and needs no GL.
_LAZY = {
    "Refiner": ("cir.refine.refiner", "Refiner"),
    "Objects": ("cir.data.objects", "Objects"),
    "Detection": ("cir.data.detections", "Detection"),
    "Estimator": ("cir.estimate.estimator", "Estimator"),
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'cir' has no attribute {name!r}")


__all__ = ["geometry", "ops", "Refiner", "Objects", "Detection", "Estimator", "__version__"]
