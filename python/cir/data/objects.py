"""Object models: meshes in metres plus what losses and metrics need.

BOP models are stored in millimetres; :func:`load_object` scales them to
metres (``scale=0.001``) as they are loaded. Textures and vertex colours are
kept on the trimesh so that the renderer can use them.
"""
from __future__ import annotations

import json
import os
import warnings
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
import trimesh

MM = 0.001  # metres per millimetre


@dataclass
class ObjectModel:
    """One object: its mesh (metres) and derived quantities.

    Attributes:
        obj_id: the object's id (BOP ``obj_id``).
        mesh: triangle mesh in metres, with its texture or vertex colours.
        diameter: largest distance between two vertices, metres.
        bbox_min, bbox_size: axis-aligned bounding box in the model frame, metres.
        points: (N, 3) float32 points sampled uniformly on the surface, metres.
        symmetries: (S, 4, 4) symmetry transformations in metres, identity first.
        path: the file it was loaded from, if any.
        info: the raw ``models_info.json`` entry (millimetres), if any.
    """

    obj_id: int
    mesh: trimesh.Trimesh
    diameter: float
    bbox_min: np.ndarray
    bbox_size: np.ndarray
    points: np.ndarray
    symmetries: np.ndarray
    path: str | None = None
    info: dict = field(default_factory=dict)

    @property
    def bbox_corners(self) -> np.ndarray:
        """(8, 3) corners of the bounding box."""
        corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=np.float64)
        return self.bbox_min + corners * self.bbox_size

    @property
    def is_symmetric(self) -> bool:
        return len(self.symmetries) > 1


def hull_points(vertices: np.ndarray) -> np.ndarray:
    """The points of ``vertices`` (N, 3) on their convex hull (all of them when they span no volume)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    try:
        return np.asarray(trimesh.convex.convex_hull(vertices).vertices, dtype=np.float64)
    except Exception:  # degenerate (flat) point sets have no 3D hull
        return vertices


def mesh_diameter(vertices: np.ndarray) -> float:
    """Largest distance between two of ``vertices`` (N, 3); the farthest pair lies on the convex hull."""
    vertices = np.asarray(vertices, dtype=np.float64)
    if len(vertices) < 2:
        return 0.0
    candidates = hull_points(vertices) if len(vertices) > 200 else vertices
    centred = candidates - candidates.mean(axis=0)
    sq = (centred**2).sum(-1)
    best = 0.0
    for start in range(0, len(centred), 1024):
        chunk = centred[start : start + 1024]
        # |a - b|^2 as |a|^2 + |b|^2 - 2 a.b: a matrix product (the pairwise differences were most of the time);
        # the farthest pair's distance is then taken directly, free of the identity's rounding
        d2 = sq[start : start + 1024, None] + sq[None, :] - 2.0 * chunk @ centred.T
        i, j = np.unravel_index(np.argmax(d2), d2.shape)
        best = max(best, float(((chunk[i] - centred[j]) ** 2).sum()))
    return float(np.sqrt(best))


def load_mesh(path: str | os.PathLike, scale: float = 1.0) -> trimesh.Trimesh:
    """Load a PLY/OBJ/GLB/... file as one triangle mesh, scaled by ``scale``.

    Raises ``FileNotFoundError`` or ``ValueError`` (naming the file) when the
    file is missing, unreadable or has no faces.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"mesh file not found: {path}")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as err:
        raise ValueError(f"could not read mesh {path}: {err}") from err
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"mesh {path} has no faces (a point cloud or empty file cannot be rendered)")
    if scale != 1.0:
        mesh.apply_scale(scale)
    return mesh


def object_symmetries(info: Mapping[str, Any] | None, scale: float = MM, max_sym_disc_step: float = 0.01) -> np.ndarray:
    """(S, 4, 4) symmetries from a ``models_info.json`` entry, translations scaled to metres.

    Discretisation follows the BOP toolkit (see :mod:`cir.geometry.symmetry`).
    """
    if not info or not (info.get("symmetries_discrete") or info.get("symmetries_continuous")):
        return np.eye(4)[None]
    from ..geometry.symmetry import symmetries  # owned by the evaluation code

    out = []
    for sym in symmetries(info, max_sym_disc_step=max_sym_disc_step):
        T = np.eye(4)
        T[:3, :3] = sym["R"]
        T[:3, 3] = np.asarray(sym["t"], dtype=np.float64).reshape(3) * scale
        out.append(T)
    return np.stack(out)


def make_object(
    mesh: trimesh.Trimesh,
    obj_id: int = 0,
    *,
    info: Mapping[str, Any] | None = None,
    info_scale: float = MM,
    n_points: int = 2000,
    seed: int = 0,
    path: str | None = None,
) -> ObjectModel:
    """Build an :class:`ObjectModel` from a mesh already in metres.

    Args:
        info: ``models_info.json`` entry for the symmetries (in its own units).
        info_scale: metres per unit of ``info`` (BOP: millimetres).
        n_points: number of surface sample points.
        seed: seed of the surface sampling (deterministic).
    """
    where = path or f"object {obj_id}"
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{where}: mesh has no faces")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError(f"{where}: mesh vertices contain NaN or inf")
    diameter = mesh_diameter(mesh.vertices)
    if diameter > 10.0 or diameter < 0.001:
        warnings.warn(
            f"{where}: object diameter is {diameter:.6g} m after scaling; expected 1 mm to 10 m. "
            "Are the units right (BOP models are in millimetres and are scaled by 0.001)?",
            stacklevel=2,
        )
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    points, _ = trimesh.sample.sample_surface(mesh, n_points, seed=seed)
    return ObjectModel(
        obj_id=int(obj_id),
        mesh=mesh,
        diameter=diameter,
        bbox_min=lo.astype(np.float64),
        bbox_size=(hi - lo).astype(np.float64),
        points=np.asarray(points, dtype=np.float32),
        symmetries=object_symmetries(info, scale=info_scale),
        path=path,
        info=dict(info or {}),
    )


def load_object(
    path: str | os.PathLike,
    obj_id: int = 0,
    *,
    scale: float = MM,
    info: Mapping[str, Any] | None = None,
    n_points: int = 2000,
    seed: int = 0,
) -> ObjectModel:
    """Load one model file. ``scale`` converts file units to metres (BOP: 0.001)."""
    mesh = load_mesh(path, scale=scale)
    return make_object(mesh, obj_id, info=info, info_scale=scale, n_points=n_points, seed=seed, path=os.fspath(path))


def model_path(models_dir: str | os.PathLike, obj_id: int) -> str:
    """The BOP file name of a model: ``obj_000001.ply``."""
    return os.path.join(os.fspath(models_dir), f"obj_{int(obj_id):06d}.ply")


def read_models_info(models_dir: str | os.PathLike) -> dict[int, dict]:
    """``models_info.json`` of a BOP models folder, keyed by integer obj_id."""
    path = os.path.join(os.fspath(models_dir), "models_info.json")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"models_info.json not found: {path}")
    try:
        with open(path) as f:
            raw = json.load(f)
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from err
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected an object keyed by obj_id, got {type(raw).__name__}")
    out = {}
    for key, entry in raw.items():
        try:
            obj_id = int(key)
        except ValueError:
            raise ValueError(f"{path}: key {key!r} is not an integer obj_id") from None
        if not isinstance(entry, dict):
            raise ValueError(f"{path}: entry {key!r} must be an object")
        out[obj_id] = entry
    return out


def stacked_points(objects: Mapping[int, ObjectModel], obj_ids: Sequence[int]) -> np.ndarray:
    """(B, P, 3) float64 model points of the objects ``obj_ids`` (repeats allowed), each cut to the
    smallest object's point count."""
    n = min(len(objects[o].points) for o in obj_ids)
    return np.stack([np.asarray(objects[o].points[:n], np.float64) for o in obj_ids])


def load_objects(
    models_dir: str | os.PathLike,
    *,
    obj_ids: list[int] | None = None,
    scale: float = MM,
    n_points: int = 2000,
    seed: int = 0,
) -> dict[int, ObjectModel]:
    """Load the models of a BOP ``models`` folder (obj_XXXXXX.ply + models_info.json).

    Args:
        obj_ids: which objects (default: all listed in models_info.json).
    """
    info = read_models_info(models_dir)
    wanted = sorted(info) if obj_ids is None else list(obj_ids)
    out = {}
    for obj_id in wanted:
        if obj_id not in info:
            raise KeyError(f"obj_id {obj_id} is not in {os.path.join(os.fspath(models_dir), 'models_info.json')} (has {sorted(info)})")
        out[obj_id] = load_object(model_path(models_dir, obj_id), obj_id, scale=scale, info=info[obj_id], n_points=n_points, seed=seed)
    return out


class Objects(Mapping):
    """The object models a refiner renders, keyed by obj_id (a read-only mapping to :class:`ObjectModel`).

    Build it with :meth:`from_bop_models` (a BOP ``models`` folder, millimetres),
    :meth:`from_meshes` (trimesh meshes, metres) or :meth:`from_files` (mesh files).
    """

    def __init__(self, models: Mapping[int, ObjectModel]):
        self._models = {int(k): v for k, v in models.items()}
        for k, v in self._models.items():
            if not isinstance(v, ObjectModel):
                raise TypeError(f"Objects: entry {k} is a {type(v).__name__}, expected ObjectModel (use Objects.from_meshes)")

    @classmethod
    def from_bop_models(cls, models_dir: str | os.PathLike, *, obj_ids: list[int] | None = None, n_points: int = 2000) -> "Objects":
        """Load ``obj_XXXXXX.ply`` + ``models_info.json`` (millimetres) from a BOP models folder."""
        return cls(load_objects(models_dir, obj_ids=obj_ids, n_points=n_points))

    @classmethod
    def from_meshes(cls, meshes: Mapping[int, trimesh.Trimesh], *, scale: float = 1.0, n_points: int = 2000) -> "Objects":
        """Meshes keyed by obj_id; ``scale`` converts their units to metres (1.0: already metres)."""
        out = {}
        for obj_id, mesh in meshes.items():
            if isinstance(mesh, trimesh.Scene):
                mesh = mesh.to_geometry() if hasattr(mesh, "to_geometry") else mesh.dump(concatenate=True)
            if not isinstance(mesh, trimesh.Trimesh):
                raise TypeError(f"Objects.from_meshes: object {obj_id} is a {type(mesh).__name__}, expected trimesh.Trimesh")
            if scale != 1.0:
                mesh = mesh.copy()
                mesh.apply_scale(scale)
            out[int(obj_id)] = make_object(mesh, int(obj_id), n_points=n_points)
        return cls(out)

    @classmethod
    def from_files(cls, paths: Mapping[int, str | os.PathLike], *, scale: float = 1.0, n_points: int = 2000) -> "Objects":
        """Mesh files (PLY, OBJ, GLB, ...) keyed by obj_id; ``scale`` converts file units to metres (BOP: 0.001)."""
        return cls({int(k): load_object(p, int(k), scale=scale, n_points=n_points) for k, p in paths.items()})

    def __getitem__(self, obj_id: int) -> ObjectModel:
        try:
            return self._models[int(obj_id)]
        except KeyError:
            raise KeyError(f"unknown obj_id {obj_id}; these objects are {sorted(self._models)}") from None

    def __iter__(self):
        return iter(self._models)

    def __len__(self) -> int:
        return len(self._models)

    def __repr__(self) -> str:
        return f"Objects({sorted(self._models)})"
