"""cir.render: headless rendering of object meshes at OpenCV-convention poses.

Importing this package selects the OpenGL platform (``PYOPENGL_PLATFORM``:
EGL by default, OSMesa as a fallback) unless the user already set it.
"""
from .context import gl_context, select_platform
from .renderer import Lighting, Renderer, SceneView, Views

__all__ = ["Renderer", "Lighting", "Views", "SceneView", "gl_context", "select_platform"]
