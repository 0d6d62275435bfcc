"""Offscreen rendering of object meshes at OpenCV-convention poses.

One pyrender scene holds every object of a :class:`Renderer`; its GPU buffers
are uploaded on the first render in a process and then reused, so a call only
changes node poses, the camera intrinsics and which meshes are visible.

The scene's world frame *is* the OpenCV camera frame: an object's node pose is
its object-to-camera matrix, and the pyrender (OpenGL) camera sits at the
origin rotated by 180 degrees about x (OpenGL looks down -z with y up). Pixel
centres are at integer coordinates, as in OpenCV and BOP: pyrender puts them
at half-integers, hence the +0.5 on the principal point.
"""
from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field
from typing import Any, Callable, Hashable, Iterable, Mapping, Sequence, TypeVar

import numpy as np

from .context import PLATFORM_HELP, gl_context, rendering, select_platform

select_platform()  # before pyrender imports OpenGL

try:
    import pyrender  # noqa: E402
except Exception as err:  # PyOpenGL fails at import when the chosen library is missing
    raise RuntimeError(f"could not load OpenGL for PYOPENGL_PLATFORM={os.environ.get('PYOPENGL_PLATFORM')!r}: {err}. {PLATFORM_HELP}") from err
import trimesh  # noqa: E402

# OpenCV camera (x right, y down, z forward) -> OpenGL camera (x right, y up, z back).
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class Lighting:
    """Scene lighting: grey ambient light plus one directional light.

    ``direction`` is the direction the light travels, in the OpenCV camera
    frame; the default (0, 0, 1) is a headlight shining along the optical axis.
    """

    ambient: float = 0.4
    intensity: float = 3.0
    direction: Sequence[float] = (0.0, 0.0, 1.0)
    color: Sequence[float] = (1.0, 1.0, 1.0)


@dataclass
class Views:
    """Renders of one object in N views."""

    rgb: np.ndarray | None  # (N, H, W, 3) uint8, None when not requested
    depth: np.ndarray  # (N, H, W) float32, metres along the optical axis, 0 = empty
    mask: np.ndarray  # (N, H, W) bool, depth > 0


@dataclass
class SceneView:
    """One render of several objects together."""

    rgb: np.ndarray | None  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres, 0 = empty
    labels: np.ndarray | None  # (H, W) int32: index into the call's object list, -1 = empty


_F = TypeVar("_F", bound=Callable[..., Any])


def _exclusive(current: bool) -> Callable[[_F], _F]:
    """Runs the method one thread at a time, with the GL context current in this thread when
    ``current`` (:func:`cir.render.context.rendering`): every renderer shares the process's context."""

    def decorate(method: _F) -> _F:
        @functools.wraps(method)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            with rendering(current):
                return method(*args, **kwargs)

        return wrapper  # type: ignore[return-value]

    return decorate


class _GLRenderer(pyrender.Renderer):
    """pyrender's renderer, optionally without its 4x multisampling.

    Single-sample rendering is about twice as fast on CPU (Mesa llvmpipe) and
    gives depth sampled exactly at pixel centres.
    """

    def __init__(self, width: int, height: int, antialias: bool):
        self._antialias = antialias
        super().__init__(width, height)

    def _configure_main_framebuffer(self):
        fresh = self._main_fb is None or self._main_fb_dims != (self.viewport_width, self.viewport_height)
        super()._configure_main_framebuffer()
        if fresh and not self._antialias:
            from OpenGL.GL import GL_DEPTH_COMPONENT24, GL_RENDERBUFFER, GL_RGBA, glBindRenderbuffer, glRenderbufferStorage

            # Re-specify the "multisample" buffers with one sample each.
            for buffer, fmt in ((self._main_cb_ms, GL_RGBA), (self._main_db_ms, GL_DEPTH_COMPONENT24)):
                glBindRenderbuffer(GL_RENDERBUFFER, buffer)
                glRenderbufferStorage(GL_RENDERBUFFER, fmt, self.viewport_width, self.viewport_height)


@dataclass
class _Entry:
    mesh: pyrender.Mesh
    nodes: list = field(default_factory=list)  # node 0 stays in the scene for good


def _as_trimesh(obj: Any, key: Hashable) -> trimesh.Trimesh:
    mesh = getattr(obj, "mesh", obj)  # ObjectModel or a bare trimesh
    if isinstance(mesh, trimesh.Scene):
        mesh = mesh.to_geometry() if hasattr(mesh, "to_geometry") else mesh.dump(concatenate=True)
    if not isinstance(mesh, trimesh.Trimesh):
        raise TypeError(f"object {key!r}: expected an ObjectModel or trimesh.Trimesh, got {type(obj).__name__}")
    if len(mesh.faces) == 0:
        raise ValueError(f"object {key!r}: mesh has no faces, nothing to render")
    return mesh


def _as_poses(poses: Any, what: str) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.shape == (4, 4):
        poses = poses[None]
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"{what}: expected 4x4 pose(s) of shape (4, 4) or (N, 4, 4), got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError(f"{what}: poses contain NaN or inf")
    return poses


def _as_intrinsics(K: Any, n: int) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape == (3, 3):
        K = np.broadcast_to(K, (n, 3, 3))
    if K.shape != (n, 3, 3):
        raise ValueError(f"K: expected (3, 3) or ({n}, 3, 3) intrinsics, got {K.shape}")
    if not np.all(np.isfinite(K)) or np.any(K[:, 0, 0] <= 0) or np.any(K[:, 1, 1] <= 0):
        raise ValueError("K: focal lengths must be positive and finite")
    return K


class Renderer:
    """Headless renderer of a fixed set of object meshes.

    Args:
        objects: ``{key: ObjectModel or trimesh.Trimesh}`` (metres), or a
            sequence of ``ObjectModel`` keyed by their ``obj_id``.
        width, height: default image size in pixels (a call may override it).
        znear, zfar: clipping distances in metres.
        lighting: default :class:`Lighting`.
        smooth: interpolate vertex normals (True) or shade faces flat.
        antialias: 4x multisampling of colour edges (twice slower on CPU);
            off by default, so depth and masks are sampled at pixel centres.
        cull_faces: skip triangles facing away from the camera (twice faster
            for textured meshes); turn off for meshes whose faces are not
            consistently oriented outwards.
        unlit: draw plain texture / vertex colours without lighting (about
            2.5x faster on CPU than the default lit shading).

    Example::

        r = Renderer(models, 320, 240)
        views = r.render(obj_id, poses, K)       # poses (7, 4, 4) object-to-camera
        views.rgb, views.depth, views.mask       # (7, 240, 320, ...)

    A renderer may be created in a parent process and then used inside
    ``torch.utils.data.DataLoader`` workers: the GL context and buffers are
    (re)built lazily in whichever process renders.
    """

    thread_safe = True  # every GL call holds the process's render lock (cir.render.context.rendering)

    def __init__(
        self,
        objects: Mapping[Hashable, Any] | Sequence[Any],
        width: int = 320,
        height: int = 240,
        *,
        znear: float = 0.01,
        zfar: float = 20.0,
        lighting: Lighting | None = None,
        smooth: bool = True,
        antialias: bool = False,
        cull_faces: bool = True,
        unlit: bool = False,
    ):
        if not (int(width) > 0 and int(height) > 0):
            raise ValueError(f"image size must be positive, got {width}x{height}")
        if not 0 < znear < zfar:
            raise ValueError(f"need 0 < znear < zfar, got znear={znear}, zfar={zfar}")
        self.width, self.height = int(width), int(height)
        self.znear, self.zfar = float(znear), float(zfar)
        self.lighting = lighting or Lighting()
        self.smooth = smooth
        self.antialias = antialias
        self.cull_faces = cull_faces
        self.unlit = unlit
        if isinstance(objects, Mapping):
            items = list(objects.items())
        else:
            if not all(hasattr(o, "obj_id") for o in objects):
                raise TypeError("objects: pass a mapping {key: ObjectModel or trimesh.Trimesh} or a sequence of ObjectModel")
            items = [(o.obj_id, o) for o in objects]
        self._meshes: dict[Hashable, trimesh.Trimesh] = {}
        for key, obj in items:
            self._meshes[key] = _as_trimesh(obj, key)
        self._materials: dict[Hashable, tuple[float, float]] = {}  # key -> (metallic, roughness)
        self._pid: int | None = None  # process whose GL state we hold

    # -- object set -------------------------------------------------------
    @property
    def keys(self) -> list:
        """Keys of the objects this renderer knows."""
        return list(self._meshes)

    @_exclusive(current=False)
    def add_object(self, key: Hashable, obj: Any) -> None:
        """Add (or replace) an object; its buffers are uploaded on the next render."""
        mesh = _as_trimesh(obj, key)
        if key in self._meshes:
            self.remove_object(key)
        self._meshes[key] = mesh
        if self._pid == os.getpid():
            self._add_to_scene(key, mesh)

    @_exclusive(current=False)
    def set_material(self, key: Hashable, *, metallic: float = 0.2, roughness: float = 0.8) -> None:
        """Surface of an object in the next renders: metallic and roughness in [0, 1] (glTF's
        metallic-roughness model; the default 0.2 / 0.8 is a matte plastic)."""
        self._check_key(key)
        for name, value in (("metallic", metallic), ("roughness", roughness)):
            if not 0.0 <= float(value) <= 1.0:
                raise ValueError(f"set_material: {name} must be in [0, 1], got {value!r}")
        self._materials[key] = (float(metallic), float(roughness))
        if self._pid == os.getpid():
            self._apply_material(key)

    def _apply_material(self, key: Hashable) -> None:
        metallic, roughness = self._materials.get(key, (0.2, 0.8))
        for primitive in self._entries[key].mesh.primitives:
            primitive.material.metallicFactor = metallic
            primitive.material.roughnessFactor = roughness

    @_exclusive(current=False)
    def remove_object(self, key: Hashable) -> None:
        """Forget an object (its GPU buffers are freed on the next render)."""
        self._check_key(key)
        del self._meshes[key]
        self._materials.pop(key, None)
        if self._pid == os.getpid():
            for node in self._entries.pop(key).nodes:
                self._scene.remove_node(node)

    def _check_key(self, key: Hashable) -> None:
        if key not in self._meshes:
            raise KeyError(f"unknown object {key!r}; this renderer has {sorted(map(str, self._meshes))}")

    # -- GL state, built once per process ----------------------------------
    def _ensure_built(self) -> None:
        gl_context()
        pid = os.getpid()
        if self._pid == pid:
            return
        # First use in this process (or after a fork): build everything afresh.
        self._gl = _GLRenderer(self.width, self.height, self.antialias)
        self._scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.0, 0.0, 0.0])
        self._camera = pyrender.IntrinsicsCamera(1.0, 1.0, 0.0, 0.0, znear=self.znear, zfar=self.zfar)
        self._scene.add(self._camera, pose=_CV_TO_GL)
        self._light = pyrender.DirectionalLight(color=np.ones(3), intensity=1.0)
        self._light_node = self._scene.add(self._light, pose=np.eye(4))
        self._entries: dict[Hashable, _Entry] = {}
        for key, mesh in self._meshes.items():
            self._add_to_scene(key, mesh)
        self._pid = pid

    def _add_to_scene(self, key: Hashable, mesh: trimesh.Trimesh) -> None:
        material = None
        visual_material = getattr(mesh.visual, "material", None)
        if isinstance(visual_material, trimesh.visual.material.SimpleMaterial) and getattr(visual_material, "image", None) is not None:
            # trimesh's default diffuse colour (0.4 grey) would darken the texture; show it as it is.
            material = pyrender.MetallicRoughnessMaterial(
                baseColorTexture=visual_material.image, baseColorFactor=[1.0, 1.0, 1.0, 1.0],
                metallicFactor=0.2, roughnessFactor=0.8, alphaMode="OPAQUE",
            )
        pmesh = pyrender.Mesh.from_trimesh(mesh, material=material, smooth=self.smooth and mesh.visual.kind != "face")
        pmesh.is_visible = False
        entry = _Entry(pmesh)
        entry.nodes.append(self._scene.add(pmesh, pose=np.eye(4)))
        self._entries[key] = entry
        if key in self._materials:
            self._apply_material(key)

    def __getstate__(self) -> dict:
        # GL objects cannot cross processes; the meshes can.
        keep = ("width", "height", "znear", "zfar", "lighting", "smooth", "antialias", "cull_faces", "unlit", "_meshes",
                "_materials")
        return {k: self.__dict__[k] for k in keep}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.__dict__.setdefault("_materials", {})
        self._pid = None

    def _set_lighting(self, lighting: Lighting) -> None:
        self._scene.ambient_light = np.full(3, float(lighting.ambient))
        self._light.intensity = float(lighting.intensity)
        self._light.color = np.asarray(lighting.color, dtype=np.float64)
        d = np.asarray(lighting.direction, dtype=np.float64)
        norm = np.linalg.norm(d)
        if not norm > 0:
            raise ValueError(f"lighting.direction must be non-zero, got {lighting.direction}")
        # A pyrender directional light shines along its local -z axis.
        z = -d / norm
        helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = np.cross(helper, z)
        x /= np.linalg.norm(x)
        pose = np.eye(4)
        pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
        self._scene.set_pose(self._light_node, pose)

    def _set_camera(self, K: np.ndarray) -> None:
        cam = self._camera
        cam.fx, cam.fy = float(K[0, 0]), float(K[1, 1])
        cam.cx, cam.cy = float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5

    def _draw(self, width: int, height: int, rgb: bool, seg: dict | None = None):
        self._gl.viewport_width, self._gl.viewport_height = width, height
        flags = pyrender.RenderFlags.OFFSCREEN
        if not self.cull_faces:
            flags |= pyrender.RenderFlags.SKIP_CULL_FACES
        if seg is not None:
            flags |= pyrender.RenderFlags.SEG
        elif not rgb:
            flags |= pyrender.RenderFlags.DEPTH_ONLY
        elif self.unlit:
            flags |= pyrender.RenderFlags.FLAT
        out = self._gl.render(self._scene, flags, seg_node_map=seg)
        if flags & pyrender.RenderFlags.DEPTH_ONLY:
            return None, out
        return out

    def _show_only(self, keys: Iterable[Hashable]) -> None:
        wanted = set(keys)
        for key, entry in self._entries.items():
            entry.mesh.is_visible = key in wanted

    # -- public rendering ---------------------------------------------------
    @_exclusive(current=True)
    def render(
        self,
        obj_id: Hashable,
        poses: Any,
        K: Any,
        *,
        rgb: bool = True,
        width: int | None = None,
        height: int | None = None,
        lighting: Lighting | None = None,
    ) -> Views:
        """Render one object alone in N views.

        Args:
            obj_id: key of the object.
            poses: (4, 4) or (N, 4, 4) object-to-camera poses (OpenCV, metres).
            K: (3, 3) intrinsics shared by all views, or (N, 3, 3).
            rgb: also produce colour images (depth-only is faster).
            width, height: image size, defaults to the renderer's.
            lighting: overrides the renderer's default lighting.
        """
        self._check_key(obj_id)
        poses = _as_poses(poses, "poses")
        K = _as_intrinsics(K, len(poses))
        w, h = width or self.width, height or self.height
        self._ensure_built()
        self._show_only([obj_id])
        self._set_lighting(lighting or self.lighting)
        node = self._entries[obj_id].nodes[0]
        colors = np.zeros((len(poses), h, w, 3), np.uint8) if rgb else None
        depths = np.zeros((len(poses), h, w), np.float32)
        try:
            for i, (pose, Ki) in enumerate(zip(poses, K)):
                self._scene.set_pose(node, pose)
                self._set_camera(Ki)
                color, depth = self._draw(w, h, rgb)
                depths[i] = depth
                if rgb:
                    colors[i] = color[..., :3]
        finally:
            self._entries[obj_id].mesh.is_visible = False
        return Views(rgb=colors, depth=depths, mask=depths > 0)

    @_exclusive(current=True)
    def render_scene(
        self,
        obj_ids: Sequence[Hashable],
        poses: Any,
        K: Any,
        *,
        rgb: bool = True,
        labels: bool = True,
        width: int | None = None,
        height: int | None = None,
        lighting: Lighting | None = None,
    ) -> SceneView:
        """Render several objects (keys may repeat) together in one view.

        Args:
            obj_ids: the object of each instance.
            poses: (N, 4, 4) object-to-camera poses, one per instance.
            K: (3, 3) intrinsics.
            labels: also return which instance each pixel shows (one more pass).
        """
        poses = _as_poses(poses, "poses")
        obj_ids = list(obj_ids)
        if len(obj_ids) != len(poses):
            raise ValueError(f"got {len(obj_ids)} obj_ids but {len(poses)} poses")
        for key in obj_ids:
            self._check_key(key)
        K = _as_intrinsics(K, 1)[0]
        w, h = width or self.width, height or self.height
        self._ensure_built()
        self._show_only(obj_ids)
        self._set_lighting(lighting or self.lighting)
        self._set_camera(K)
        # Instance k of a key uses that key's k-th node; extra nodes share the mesh.
        used: dict[Hashable, int] = {}
        nodes = []
        added = []
        for key, pose in zip(obj_ids, poses):
            entry = self._entries[key]
            k = used.get(key, 0)
            used[key] = k + 1
            if k == len(entry.nodes):
                entry.nodes.append(self._scene.add(entry.mesh, pose=pose))
                added.append((entry, entry.nodes[-1]))
            else:
                self._scene.set_pose(entry.nodes[k], pose)
            nodes.append(entry.nodes[k])
        try:
            color, depth = self._draw(w, h, rgb)
            label_im = None
            if labels:
                # Instance i is drawn in colour i + 1 (24-bit), background stays 0.
                seg = {n: [(i + 1) & 255, ((i + 1) >> 8) & 255, ((i + 1) >> 16) & 255] for i, n in enumerate(nodes)}
                seg_im, _ = self._draw(w, h, True, seg)
                seg_im = seg_im[..., :3].astype(np.int32)
                label_im = (seg_im[..., 0] | (seg_im[..., 1] << 8) | (seg_im[..., 2] << 16)) - 1
        finally:
            for entry, node in added:
                self._scene.remove_node(node)
                entry.nodes.remove(node)
            self._show_only([])
        return SceneView(rgb=color[..., :3].copy() if rgb else None, depth=depth, labels=label_im)
