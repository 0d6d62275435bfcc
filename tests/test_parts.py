"""Procedural parts (cir.data.parts): closed, outward-facing meshes with the shape each promises."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from cir.data import parts
from cir.data.procedural import procedural_object


@pytest.mark.parametrize("kind", ["plate", "ring", "tool"])
def test_solid_parts_are_closed_and_face_outwards(kind):
    rng = np.random.default_rng(0)
    for _ in range(4):
        mesh, _ = parts.BUILDERS[kind](rng)
        assert mesh.is_watertight and mesh.volume > 0


def test_plates_are_thin_and_have_holes():
    rng = np.random.default_rng(1)
    genus = []
    for _ in range(6):
        mesh, _ = parts.plate(rng)
        extent = np.sort(np.ptp(mesh.vertices, axis=0))
        assert extent[0] < 0.15 * extent[2]  # thin
        genus.append(1 - mesh.euler_number // 2)
    assert max(genus) >= 1  # a hole through the plate


def test_cups_are_hollow():
    rng = np.random.default_rng(2)
    for _ in range(4):
        mesh, info = parts.cup(rng)
        assert mesh.volume > 0
        assert mesh.volume < 0.7 * mesh.convex_hull.volume  # the cavity


def _max_gap(points: np.ndarray, moved: np.ndarray) -> float:
    from scipy.spatial import cKDTree

    return float(cKDTree(points).query(moved)[0].max())


@pytest.mark.parametrize("kind", ["ring", "cup"])
def test_declared_symmetries_map_the_surface_onto_itself(kind):
    rng = np.random.default_rng(4)
    for _ in range(10):  # a cup with a handle declares none: draw until one without
        obj = procedural_object(1, rng, kind=kind, textured=False, variety="rich")
        if obj.is_symmetric:
            break
    assert obj.is_symmetric
    dense = trimesh.sample.sample_surface_even(obj.mesh, 20000, seed=0)[0]
    for T in obj.symmetries[1:: max(1, len(obj.symmetries) // 7)]:
        moved = obj.points @ T[:3, :3].T + T[:3, 3]
        assert _max_gap(dense, moved) < 0.02 * obj.diameter


def test_rich_objects_fit_the_size_range_and_bad_kinds_fail():
    rng = np.random.default_rng(5)
    for kind in parts.PART_KINDS:
        obj = procedural_object(1, rng, kind=kind, variety="rich")
        assert 0.05 - 1e-9 <= obj.diameter <= 0.30 + 1e-9
    with pytest.raises(ValueError, match="kind must be one of"):
        procedural_object(1, rng, kind="teapot")
    with pytest.raises(ValueError, match="variety must be one of"):
        procedural_object(1, rng, variety="fancy")
