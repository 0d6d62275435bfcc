"""Procedural man-made parts: the shapes the basic families lack.

* ``plate``: a thin flat part (rectangle, disc or L outline) with round holes,
* ``ring``: a torus, thin or thick,
* ``cup``: a hollow solid of revolution (a concavity), with a handle or not,
* ``tool``: a long thin handle with a head (box, ball or flat blade).

Each builder takes a ``numpy.random.Generator`` and returns ``(mesh, info)``
like the families of :mod:`cir.data.procedural`, in arbitrary units around
the origin; ``info`` declares the shape's symmetries in BOP's format.
"""
from __future__ import annotations

import numpy as np
import trimesh

PART_KINDS = ("plate", "ring", "cup", "tool")

_HALF_TURN_X = np.diag([1.0, -1.0, -1.0, 1.0])
_Z_AXIS = {"axis": [0, 0, 1], "offset": [0, 0, 0]}


def _oriented(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Faces outwards (positive enclosed volume), as back-face culling needs."""
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def plate(rng: np.random.Generator, n: int = 48) -> tuple[trimesh.Trimesh, dict]:
    """A flat slab on an n x n grid: cells inside the outline and outside every hole are solid."""
    centres = (np.arange(n) + 0.5) / n * 2 - 1
    x, y = np.meshgrid(centres, centres, indexing="ij")
    outline = int(rng.integers(3))
    aspect = rng.uniform(0.35, 1.0)
    y = y / aspect
    if outline == 0:  # rectangle
        solid = (np.abs(y) <= 1.0)
    elif outline == 1:  # disc
        solid = x ** 2 + y ** 2 <= 1.0
    else:  # L: a rectangle with one quadrant cut away
        solid = (np.abs(y) <= 1.0) & ~((x > 0.1) & (y > 0.1 / aspect))
    for _ in range(int(rng.integers(1, 5))):
        c = rng.uniform(-0.7, 0.7, size=2)
        r = rng.uniform(0.08, 0.3)
        solid &= (x - c[0]) ** 2 + (y - c[1]) ** 2 * aspect ** 2 > r ** 2
    if solid.sum() < n:  # the holes ate it: keep the outline
        solid = np.abs(y) <= 1.0
    thickness = rng.uniform(0.02, 0.12)
    grid = np.linspace(-1, 1, n + 1)
    gx, gy = np.meshgrid(grid, grid * aspect, indexing="ij")

    def vid(i, j, top):  # vertex index of grid corner (i, j) on the top or bottom face
        return (i * (n + 1) + j) + (n + 1) ** 2 * int(top)

    vertices = np.concatenate([np.stack([gx, gy, np.full_like(gx, -thickness)], -1).reshape(-1, 3),
                               np.stack([gx, gy, np.full_like(gx, thickness)], -1).reshape(-1, 3)])
    faces = []
    padded = np.pad(solid, 1)
    for i, j in zip(*np.nonzero(solid)):
        a, b, c, d = (i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)  # counter-clockwise seen from +z
        faces += [[vid(*a, 1), vid(*b, 1), vid(*c, 1)], [vid(*a, 1), vid(*c, 1), vid(*d, 1)]]
        faces += [[vid(*a, 0), vid(*c, 0), vid(*b, 0)], [vid(*a, 0), vid(*d, 0), vid(*c, 0)]]
        # A wall on every edge to an empty cell, wound to face that cell.
        for (di, dj), (p, q) in (((-1, 0), (d, a)), ((1, 0), (b, c)), ((0, -1), (a, b)), ((0, 1), (c, d))):
            if not padded[i + 1 + di, j + 1 + dj]:
                faces += [[vid(*p, 0), vid(*q, 0), vid(*q, 1)], [vid(*p, 0), vid(*q, 1), vid(*p, 1)]]
    mesh = trimesh.Trimesh(vertices, np.asarray(faces), process=False)
    mesh.remove_unreferenced_vertices()
    return _oriented(mesh), {}


def ring(rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict]:
    """A torus about z: continuous symmetry about z, and a half turn about x."""
    mesh = trimesh.creation.torus(major_radius=1.0, minor_radius=rng.uniform(0.06, 0.35),
                                  major_sections=48, minor_sections=16)
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    return _oriented(mesh), {"symmetries_continuous": [_Z_AXIS],
                             "symmetries_discrete": [_HALF_TURN_X.reshape(-1).tolist()]}


def _lathe(r: np.ndarray, z: np.ndarray, sections: int = 48) -> trimesh.Trimesh:
    """Revolve a closed (r, z) profile that starts and ends on the axis; with UVs from the grid."""
    from .procedural import _grid_mesh

    theta = np.linspace(0, 2 * np.pi, sections + 1)[None, :]
    pts = np.stack([r[:, None] * np.cos(theta), r[:, None] * np.sin(theta), z[:, None] * np.ones_like(theta)], -1)
    v, f, uv = _grid_mesh(pts)
    mesh = trimesh.Trimesh(v, f, process=False)
    keep = mesh.area_faces > 1e-14
    mesh.update_faces(keep)
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv)
    mesh.remove_unreferenced_vertices()
    return _oriented(mesh)


def _handle(rng: np.random.Generator, radius: float, height: float) -> trimesh.Trimesh:
    """A C-shaped tube on the +x side whose ends sink into a wall of the given radius."""
    span = rng.uniform(0.4, 0.8) * height  # distance between the two attachment points
    bulge = rng.uniform(0.3, 0.6)
    tube = rng.uniform(0.05, 0.1)
    t = np.linspace(-np.pi / 2, np.pi / 2, 24)
    centre = np.stack([radius - 0.5 * tube + bulge * np.cos(t), np.zeros_like(t), 0.5 * span * np.sin(t)], -1)
    tangent = np.gradient(centre, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    side = np.array([0.0, 1.0, 0.0])
    normal = np.cross(side, tangent)
    phi = np.linspace(0, 2 * np.pi, 13)[None, :, None]
    pts = centre[:, None] + tube * (np.cos(phi) * normal[:, None] + np.sin(phi) * side)
    nv, nu, _ = pts.shape
    idx = np.arange(nv * nu).reshape(nv, nu)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    mesh = trimesh.Trimesh(pts.reshape(-1, 3), faces, process=False)
    # An open tube has no volume to orient by: point its faces away from the centre line.
    tri = mesh.triangles_center
    nearest = centre[np.argmin(((tri[:, None] - centre[None]) ** 2).sum(-1), axis=1)]
    if np.mean(np.sum((tri - nearest) * mesh.face_normals, axis=1)) < 0:
        mesh.invert()
    return mesh


def cup(rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict]:
    """A hollow vessel (cup, bowl, pot): continuous symmetry about z unless it has a handle."""
    m = 8
    bowl = rng.random() < 0.4
    height = rng.uniform(0.3, 0.7) if bowl else rng.uniform(0.8, 1.6)
    r_bottom = rng.uniform(0.3, 0.8)
    r_top = rng.uniform(0.8, 1.0) if bowl else r_bottom * rng.uniform(0.8, 1.3)
    s = np.linspace(0, 1, m)
    outer = r_bottom + (r_top - r_bottom) * s ** (0.5 if bowl else 1.0)
    wall = rng.uniform(0.04, 0.12)
    floor = rng.uniform(0.05, 0.2) * height
    z_out = -height / 2 + height * s
    z_in = np.linspace(height / 2, -height / 2 + floor, m)
    inner = np.maximum(np.interp(z_in, z_out, outer) - wall, 0.05)
    r = np.concatenate([[0.0], outer, inner, [0.0]])
    z = np.concatenate([[-height / 2], z_out, z_in, [z_in[-1]]])
    mesh = _lathe(r, z)
    if not bowl and rng.random() < 0.7:
        handle = _handle(rng, float(np.interp(0.0, z_out, outer)), height)
        uv = np.concatenate([mesh.visual.uv, np.zeros((len(handle.vertices), 2)) + 0.5])
        mesh = trimesh.util.concatenate([trimesh.Trimesh(mesh.vertices, mesh.faces, process=False), handle])
        mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        mesh.visual = trimesh.visual.TextureVisuals(uv=uv)
        return mesh, {}
    return mesh, {"symmetries_continuous": [_Z_AXIS]}


def tool(rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict]:
    """A long thin handle along z with a head at one end: thin, and asymmetric."""
    length = 2.0
    radius = rng.uniform(0.03, 0.09) * length
    handle = trimesh.creation.cylinder(radius=radius, height=length * rng.uniform(0.6, 0.85), sections=16)
    handle.apply_translation([0, 0, -0.15 * length])
    kind = int(rng.integers(3))
    if kind == 0:  # hammer-like block
        head = trimesh.creation.box(extents=[rng.uniform(0.4, 0.9), rng.uniform(0.12, 0.3), rng.uniform(0.15, 0.35)])
    elif kind == 1:  # knob
        head = trimesh.creation.icosphere(subdivisions=2, radius=rng.uniform(0.1, 0.25))
    else:  # flat blade
        head = trimesh.creation.box(extents=[rng.uniform(0.15, 0.4), rng.uniform(0.01, 0.04), rng.uniform(0.5, 0.9)])
    head.apply_translation([rng.uniform(-0.1, 0.2), 0, 0.35 * length])
    mesh = trimesh.util.concatenate([handle, head])
    return trimesh.Trimesh(mesh.vertices, mesh.faces, process=False), {}


BUILDERS = {"plate": plate, "ring": ring, "cup": cup, "tool": tool}
