"""cir: 6D object pose refinement by Coupled Iterative Refinement.

Poses are 4x4 object-to-camera matrices in metres, OpenCV camera convention
(x right, y down, z forward). Twists are (v, w), translation first, and updates
are applied on the left: G <- exp(delta) @ G.
"""
from __future__ import annotations

__version__ = "0.1.0"

from . import geometry, ops  # noqa: F401  (light imports; rendering and data load lazily)

__all__ = ["geometry", "ops", "__version__"]
