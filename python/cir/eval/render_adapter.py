"""The ``renderer`` VSD needs, on top of :class:`cir.render.Renderer`.

BOP error code asks ``renderer.render_object(obj_id, R, t, fx, fy, cx, cy)``
for ``{"depth": ...}`` in millimetres with R 3x3 and t in mm. ``cir.render``
works in metres with 4x4 poses; this adapter converts both ways.
"""
from __future__ import annotations

from typing import Any, Hashable, Mapping

import numpy as np

__all__ = ["DepthRenderer"]


class DepthRenderer:
    """Depth-only renders in mm for :func:`cir.eval.vsd`.

    Args:
        renderer: a :class:`cir.render.Renderer` whose objects are keyed by
            obj_id, with meshes in metres; its width and height are the
            image size.

    Use :meth:`from_objects` to build one from ``{obj_id: ObjectModel or trimesh}``.
    """

    def __init__(self, renderer: Any):
        self.renderer = renderer
        self.width, self.height = renderer.width, renderer.height

    def resize(self, width: int, height: int) -> None:
        """Render at ``width`` x ``height`` from now on (the test image's size)."""
        self.width, self.height = int(width), int(height)

    @classmethod
    def from_objects(cls, objects: Mapping[Hashable, Any], width: int, height: int, **kwargs: Any) -> "DepthRenderer":
        """A new renderer of ``objects`` (meshes in metres) at ``width`` x ``height``."""
        from cir.render import Renderer  # lazy: pulls in OpenGL

        return cls(Renderer(objects, width, height, **kwargs))

    def render_object(self, obj_id: Hashable, R: Any, t: Any, fx: float, fy: float, cx: float, cy: float) -> dict:
        """``{"depth": (H, W) float32 mm, 0 where the object is absent}`` of one object alone."""
        pose = np.eye(4)
        pose[:3, :3] = np.asarray(R, dtype=np.float64).reshape(3, 3)
        pose[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3) / 1000.0
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)
        views = self.renderer.render(obj_id, pose, K, rgb=False, width=self.width, height=self.height)
        return {"depth": views.depth[0] * np.float32(1000.0)}
