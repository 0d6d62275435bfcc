"""Procedural object models for synthetic datasets.

Four families of shapes, each built around the origin and scaled to a random
diameter of 5-30 cm:

* superquadrics (rounded boxes to pinched stars, via the signed-power
  parametrisation of the sphere),
* solids of revolution (a random lathe profile: bottles, cups, cones),
* extrusions of star-shaped polygons (gears, stars, random blobs),
* compositions of primitives (boxes, cylinders and spheres glued together).

Half the objects are textured (a random procedural image), the others are
texture-poor (one flat colour). Symmetries are declared, in the BOP
``models_info.json`` format, only where both shape and appearance have them:
texture-poor solids of revolution (continuous about z), texture-poor regular
extrusions (discrete about z) and texture-poor superquadrics (half turns).

``variety="rich"`` adds the man-made parts of :mod:`cir.data.parts` (plates
with holes, rings, hollow cups with handles, tools), repetitive textures,
dark colours and a surface material (metallic or matte) that
:class:`cir.data.synth.SceneGenerator` renders but the written models do not
carry. ``"basic"`` (the default) draws exactly what it always drew, so
datasets made from a seed stay the same.
"""
from __future__ import annotations

import math

import numpy as np
import trimesh
from PIL import Image

from .objects import ObjectModel, make_object, mesh_diameter
from .parts import BUILDERS as PART_BUILDERS, PART_KINDS

KINDS = ("superquadric", "revolution", "extrusion", "composite")
RICH_KINDS = KINDS + PART_KINDS
VARIETIES = ("basic", "rich")


# -- textures --------------------------------------------------------------
def random_texture(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """(size, size, 3) uint8: blurred colour noise plus stripes or checks, so features are trackable."""
    import cv2

    palette = rng.integers(0, 256, size=(rng.integers(2, 6), 3))
    coarse = rng.integers(0, len(palette), size=(rng.integers(4, 16),) * 2)
    im = palette[coarse].astype(np.float32)
    im = cv2.resize(im, (size, size), interpolation=cv2.INTER_NEAREST)
    ys, xs = np.mgrid[0:size, 0:size] / size
    pattern = rng.integers(3)
    freq = rng.uniform(4, 24)
    if pattern == 0:
        wave = np.sin(2 * np.pi * freq * (xs * math.cos(freq) + ys * math.sin(freq)))
    elif pattern == 1:
        wave = np.sign(np.sin(2 * np.pi * freq * xs) * np.sin(2 * np.pi * freq * ys))
    else:
        wave = np.zeros_like(xs)
    im += 50.0 * wave[..., None] * rng.uniform(0.3, 1.0, size=3)
    im += rng.normal(0, 25, size=(size, size, 3))
    im = cv2.GaussianBlur(im, (0, 0), rng.uniform(0.5, 2.0))
    return np.clip(im, 0, 255).astype(np.uint8)


def repetitive_texture(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """(size, size, 3) uint8: a fine two-colour checkerboard, stripes or dots, the same everywhere."""
    a, b = rng.integers(0, 256, size=(2, 3)).astype(np.float32)
    period = size / rng.uniform(8, 32)
    ys, xs = np.mgrid[0:size, 0:size] / period
    pattern = rng.integers(3)
    if pattern == 0:
        on = (np.floor(xs) + np.floor(ys)) % 2 == 0
    elif pattern == 1:
        on = np.floor(xs + ys * rng.uniform(-1, 1)) % 2 == 0
    else:
        on = (xs % 1 - 0.5) ** 2 + (ys % 1 - 0.5) ** 2 < rng.uniform(0.04, 0.16)
    im = np.where(on[..., None], a, b) + rng.normal(0, 4, size=(size, size, 3))
    return np.clip(im, 0, 255).astype(np.uint8)


def _unshare(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Give every face its own three vertices, so edges render sharp (flat shading)."""
    return trimesh.Trimesh(mesh.vertices[mesh.faces].reshape(-1, 3), np.arange(3 * len(mesh.faces)).reshape(-1, 3), process=False)


def _box_uv(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Planar UV per face along its dominant normal axis (no seams); needs unshared vertices."""
    axis = np.abs(mesh.face_normals).argmax(1).repeat(3)
    v = mesh.vertices
    span = max(float(np.ptp(v, axis=0).max()), 1e-9)
    keep = np.array([[1, 2], [0, 2], [0, 1]])[axis]
    uv = np.take_along_axis(v, keep, axis=1) / span + 0.5
    # Offset the three projections so they use different parts of the texture.
    uv = (uv * 0.5 + 0.25 * np.array([[0, 0], [1, 0], [0, 1]])[axis]) % 1.0
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv)
    return mesh


# -- shapes ----------------------------------------------------------------
def _grid_mesh(points: np.ndarray, closed_u: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate an (nv, nu, 3) grid; rows are the poles/ends. Returns vertices, faces, uv."""
    nv, nu, _ = points.shape
    idx = np.arange(nv * nu).reshape(nv, nu)
    a, b = idx[:-1, :-1], idx[:-1, 1:]
    c, d = idx[1:, :-1], idx[1:, 1:]
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    us, vs = np.meshgrid(np.linspace(0, 1, nu), np.linspace(0, 1, nv))
    return points.reshape(-1, 3), faces, np.stack([us, 1 - vs], -1).reshape(-1, 2)


def _clean(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray | None = None) -> trimesh.Trimesh:
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    # Drop degenerate triangles at poles; they carry no surface.
    keep = mesh.area_faces > 1e-14
    mesh.update_faces(keep)
    if uv is not None:
        mesh.visual = trimesh.visual.TextureVisuals(uv=uv)
    mesh.remove_unreferenced_vertices()
    # Seam and pole duplicates keep the grid from being watertight, so orient by the
    # sign of the enclosed volume (faces point outwards when it is positive).
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def superquadric(rng: np.random.Generator, n: int = 48) -> tuple[trimesh.Trimesh, dict]:
    """Superellipsoid with random half-axes and exponents; symmetric under half turns about x, y, z."""
    axes = rng.uniform(0.4, 1.0, size=3)
    e1, e2 = rng.uniform(0.2, 1.6, size=2)
    eta = np.linspace(-np.pi / 2, np.pi / 2, n // 2 + 1)[:, None]
    omega = np.linspace(-np.pi, np.pi, n + 1)[None, :]

    def spow(x, e):
        return np.sign(x) * np.abs(x) ** e

    x = axes[0] * spow(np.cos(eta), e1) * spow(np.cos(omega), e2)
    y = axes[1] * spow(np.cos(eta), e1) * spow(np.sin(omega), e2)
    z = axes[2] * spow(np.sin(eta), e1) * np.ones_like(omega)
    v, f, uv = _grid_mesh(np.stack([x, y, z], -1))
    mesh = _clean(v, f, uv)
    half_turns = [np.diag([1.0, -1.0, -1.0, 1.0]), np.diag([-1.0, 1.0, -1.0, 1.0]), np.diag([-1.0, -1.0, 1.0, 1.0])]
    return mesh, {"symmetries_discrete": [T.reshape(-1).tolist() for T in half_turns]}


def revolution(rng: np.random.Generator, n: int = 48) -> tuple[trimesh.Trimesh, dict]:
    """Lathe a random smooth radius profile about z; continuous symmetry about z."""
    m = 12
    z = np.linspace(-1.0, 1.0, m)
    radius = np.clip(np.cumsum(rng.normal(0, 0.15, m)) + rng.uniform(0.3, 0.7), 0.12, 0.9)
    radius = np.convolve(np.pad(radius, 1, mode="edge"), np.ones(3) / 3, mode="valid")
    # Close both ends with a cap ring at radius 0.
    z = np.concatenate([[z[0]], z, [z[-1]]])
    radius = np.concatenate([[0.0], radius, [0.0]])
    theta = np.linspace(0, 2 * np.pi, n + 1)[None, :]
    pts = np.stack([radius[:, None] * np.cos(theta), radius[:, None] * np.sin(theta), z[:, None] * np.ones_like(theta)], -1)
    v, f, uv = _grid_mesh(pts)
    mesh = _clean(v, f, uv)
    return mesh, {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}


def extrusion(rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict]:
    """Extrude a star-shaped polygon along z; a regular star/gear has k-fold symmetry about z."""
    regular = rng.random() < 0.6
    if regular:
        k = int(rng.integers(3, 9))
        teeth = int(rng.integers(1, 3))
        angles = np.linspace(0, 2 * np.pi, k * 2 * teeth, endpoint=False)
        radii = np.where(np.arange(len(angles)) % (2 * teeth) < teeth, 1.0, rng.uniform(0.4, 0.8))
    else:
        k = 1
        angles = np.sort(rng.uniform(0, 2 * np.pi, int(rng.integers(5, 12))))
        radii = rng.uniform(0.4, 1.0, len(angles))
    ring = np.stack([radii * np.cos(angles), radii * np.sin(angles)], -1)
    h = rng.uniform(0.15, 0.8)
    p = len(ring)
    bottom = np.concatenate([ring, np.full((p, 1), -h)], 1)
    top = np.concatenate([ring, np.full((p, 1), h)], 1)
    vertices = np.concatenate([bottom, top, [[0, 0, -h], [0, 0, h]]])
    i = np.arange(p)
    j = (i + 1) % p
    cb, ct = 2 * p, 2 * p + 1
    faces = np.concatenate([
        np.stack([i, j, p + j], 1), np.stack([i, p + j, p + i], 1),  # sides
        np.stack([np.full(p, cb), j, i], 1),  # bottom cap (fan: the polygon is star-shaped)
        np.stack([np.full(p, ct), p + i, p + j], 1),  # top cap
    ])
    mesh = _clean(vertices, faces)
    mesh = mesh.subdivide()  # finer triangles shade and sample better
    info: dict = {}
    if regular:
        syms = []
        for s in range(1, k):
            a = 2 * np.pi * s / k
            T = np.eye(4)
            T[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
            syms.append(T.reshape(-1).tolist())
        info["symmetries_discrete"] = syms
    return mesh, info


def composite(rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict]:
    """2-4 boxes, cylinders and spheres glued at random offsets; generally asymmetric."""
    parts = []
    for i in range(int(rng.integers(2, 5))):
        kind = rng.integers(3)
        size = rng.uniform(0.25, 0.8, size=3)
        if kind == 0:
            part = trimesh.creation.box(extents=size)
        elif kind == 1:
            part = trimesh.creation.cylinder(radius=size[0] / 2, height=size[1], sections=32)
        else:
            part = trimesh.creation.icosphere(subdivisions=2, radius=size[0] / 2)
        R = trimesh.transformations.random_rotation_matrix(rng.random(3))
        R[:3, 3] = 0.0 if i == 0 else rng.uniform(-0.35, 0.35, size=3)
        part.apply_transform(R)
        parts.append(part)
    mesh = trimesh.util.concatenate(parts)
    return trimesh.Trimesh(mesh.vertices, mesh.faces, process=False), {}


# -- objects ---------------------------------------------------------------
def _moved_symmetries(info: dict, shift: np.ndarray, scale: float) -> dict:
    """Symmetries of a shape after ``v -> (v - shift) * scale``, as BOP stores them."""
    out = {}
    if info.get("symmetries_discrete"):
        out["symmetries_discrete"] = []
        for flat in info["symmetries_discrete"]:
            T = np.asarray(flat, dtype=np.float64).reshape(4, 4).copy()
            # v' = R v + t in old coordinates becomes R u + (R shift + t - shift) in shifted ones.
            T[:3, 3] = (T[:3, :3] @ shift + T[:3, 3] - shift) * scale
            out["symmetries_discrete"].append(T.reshape(-1).tolist())
    if info.get("symmetries_continuous"):
        out["symmetries_continuous"] = [
            {"axis": list(map(float, s["axis"])), "offset": ((np.asarray(s["offset"], float) - shift) * scale).tolist()}
            for s in info["symmetries_continuous"]
        ]
    return out


BUILDERS = {"superquadric": superquadric, "revolution": revolution, "extrusion": extrusion, "composite": composite,
            **PART_BUILDERS}
_FLAT_SHADED = ("extrusion", "composite", "plate", "tool")


def procedural_object(obj_id: int, rng: np.random.Generator, kind: str | None = None, textured: bool | None = None,
                      variety: str = "basic") -> ObjectModel:
    """One random object in metres, with its models_info entry (mm) in ``.info``.

    ``variety``: ``"basic"`` or ``"rich"`` (see the module docstring).
    """
    if variety not in VARIETIES:
        raise ValueError(f"variety must be one of {VARIETIES}, got {variety!r}")
    kinds = KINDS if variety == "basic" else RICH_KINDS
    kind = kind or kinds[int(rng.integers(len(kinds)))]
    if kind not in BUILDERS:
        raise ValueError(f"kind must be one of {tuple(BUILDERS)}, got {kind!r}")
    textured = bool(rng.random() < 0.5) if textured is None else textured
    mesh, info = BUILDERS[kind](rng)
    if kind in _FLAT_SHADED:
        mesh = _unshare(mesh)
    # Centre on the bounding box and scale to the drawn diameter (symmetries follow along).
    centre = (mesh.vertices.min(0) + mesh.vertices.max(0)) / 2
    mesh.apply_translation(-centre)
    diameter = rng.uniform(0.05, 0.30)
    scale = diameter / float(mesh_diameter(mesh.vertices))
    mesh.apply_scale(scale)
    info = _moved_symmetries(info, centre, scale / 0.001)
    rich = variety == "rich"
    if textured:
        if mesh.visual.kind != "texture" or mesh.visual.uv is None:
            mesh = _box_uv(_unshare(mesh) if kind not in _FLAT_SHADED else mesh)
        texture = repetitive_texture if rich and rng.random() < 0.4 else random_texture
        image = Image.fromarray(texture(rng))
        mesh.visual = trimesh.visual.TextureVisuals(uv=mesh.visual.uv, image=image)
        info = {}  # the texture breaks the shape's symmetry
    else:
        low = 5 if rich and rng.random() < 0.3 else 30  # rich: some near-black objects
        high = 60 if low == 5 else 256
        colour = np.append(rng.integers(low, high, size=3), 255).astype(np.uint8)
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.tile(colour, (len(mesh.vertices), 1)))
    info["kind"] = kind
    info["textured"] = textured
    if rich:
        metallic = rng.random() < 0.25
        info["material"] = {"metallic": float(rng.uniform(0.7, 1.0) if metallic else rng.uniform(0.0, 0.3)),
                            "roughness": float(rng.uniform(0.15, 0.4) if metallic else rng.uniform(0.5, 1.0))}
    return make_object(mesh, obj_id, info=info, info_scale=0.001)


def procedural_objects(count: int = 8, seed: int = 0, variety: str = "basic",
                       first_id: int = 1) -> dict[int, ObjectModel]:
    """``count`` objects with ids first_id..first_id + count - 1, covering every shape family,
    deterministic in ``seed`` (the ids do not change the shapes).

    The first two rounds of the families are textured, then not; later objects toss a coin.
    ``first_id`` > 1 keeps the ids of two datasets apart, so one run can train on both.
    """
    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}")
    if isinstance(first_id, bool) or not isinstance(first_id, (int, np.integer)) or not 1 <= first_id <= 999_999 - count + 1:
        raise ValueError(f"first_id must be an int in [1, {999_999 - count + 1}] (BOP writes 6-digit object ids), "
                         f"got {first_id!r}")
    if variety not in VARIETIES:
        raise ValueError(f"variety must be one of {VARIETIES}, got {variety!r}")
    kinds = KINDS if variety == "basic" else RICH_KINDS
    rng = np.random.default_rng(seed)
    out = {}
    for i in range(count):
        kind = kinds[i % len(kinds)]
        textured = (i // len(kinds)) % 2 == 0 if i < 2 * len(kinds) else None
        obj_id = int(first_id) + i
        out[obj_id] = procedural_object(obj_id, rng, kind=kind, textured=textured, variety=variety)
    return out
