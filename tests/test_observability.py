"""What an object's shape shows of its motion, and holding the rest to a prior pose."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from PIL import Image

from cir.geometry.observability import appearance_spread, hold_unseen, shape_information, unseen_filter


def _turn(axis, angle: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = trimesh.transformations.rotation_matrix(angle, axis)[:3, :3]
    return T


def _pose(z: float = 0.6) -> np.ndarray:
    T = _turn([1, 1, 0], 0.7)
    T[:3, 3] = [0.05, -0.02, z]
    return T


def test_a_solid_of_revolution_hides_its_turn_about_the_axis_and_a_box_hides_nothing():
    cylinder = trimesh.creation.cylinder(radius=0.05, height=0.12, sections=64)  # axis z, centred
    e, U = np.linalg.eigh(shape_information(cylinder).matrix)
    assert e[0] < 1e-3 < 0.02 < e[1]
    np.testing.assert_allclose(np.abs(U[:, 0]), [0, 0, 0, 0, 0, 1], atol=0.02)  # the turn about z
    box = trimesh.creation.box([0.1, 0.06, 0.04])
    assert np.linalg.eigvalsh(shape_information(box).matrix)[0] > 0.02
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    e = np.linalg.eigvalsh(shape_information(sphere).matrix)
    assert e[2] < 1e-3 < 0.2 < e[3]  # every turn of a sphere is unseen, no shift is
    assert np.all(e <= 1 + 1e-9)


def test_an_off_centre_axis_is_found_too():
    cylinder = trimesh.creation.cylinder(radius=0.05, height=0.12, sections=64)
    cylinder.apply_translation([0.2, 0.0, 0.0])  # the axis no longer passes through the model origin
    info = shape_information(cylinder)
    np.testing.assert_allclose(info.centre, [0.2, 0, 0], atol=1e-9)
    assert np.linalg.eigvalsh(info.matrix)[0] < 1e-3


def test_hold_keeps_the_shown_motion_and_removes_the_unseen_turn():
    cylinder = trimesh.creation.cylinder(radius=0.05, height=0.12, sections=64)
    cylinder.apply_translation([0.0, 0.03, 0.0])
    info = shape_information(cylinder)
    prior = _pose()
    C = np.eye(4)
    C[:3, 3] = info.centre
    about_axis = C @ _turn([0, 0, 1], 0.5) @ np.linalg.inv(C)  # turned 29 degrees about its own axis
    shift = np.eye(4)
    shift[:3, 3] = [0.01, 0.0, -0.005]
    tilt = C @ _turn([1, 0, 0], 0.2) @ np.linalg.inv(C)  # a tilt the silhouette shows
    # the turn about the axis is undone; the shift and the tilt stay
    np.testing.assert_allclose(hold_unseen(prior @ about_axis, prior, info, 0.003), prior, atol=3e-3)
    np.testing.assert_allclose(hold_unseen(prior @ shift, prior, info, 0.003), prior @ shift, atol=1e-3)
    np.testing.assert_allclose(hold_unseen(prior @ tilt, prior, info, 0.003), prior @ tilt, atol=3e-3)
    # a frame's motion, both at once: held in the first order (the twists do not commute)
    small_tilt, small_turn = C @ _turn([1, 0, 0], 0.05) @ np.linalg.inv(C), C @ _turn([0, 0, 1], 0.15) @ np.linalg.inv(C)
    both = hold_unseen(prior @ small_tilt @ small_turn, prior, info, 0.003)
    angle = np.degrees(np.arccos(np.clip((np.trace((prior @ small_tilt)[:3, :3].T @ both[:3, :3]) - 1) / 2, -1, 1)))
    assert angle < 0.5, angle
    np.testing.assert_allclose(hold_unseen(prior, prior, info, 0.003), prior, atol=1e-12)


def test_the_filter_passes_what_is_well_above_the_tolerance():
    info = shape_information(trimesh.creation.box([0.1, 0.06, 0.04]))
    np.testing.assert_allclose(unseen_filter(info, 1e-4), np.eye(6), atol=1e-4)
    with pytest.raises(ValueError, match="tolerance must be > 0"):
        unseen_filter(info, 0.0)


def test_appearance_spread_tells_one_colour_from_texture():
    box = trimesh.creation.box([0.1, 0.06, 0.04])
    assert appearance_spread(box) < 2.0  # trimesh's default grey
    plain = box.copy()
    plain.visual = trimesh.visual.ColorVisuals(plain, vertex_colors=np.tile([200, 30, 30, 255], (len(plain.vertices), 1)))
    assert appearance_spread(plain) < 2.0
    rng = np.random.default_rng(0)
    spotted = box.copy()
    spotted.visual = trimesh.visual.ColorVisuals(spotted, vertex_colors=rng.integers(0, 255, (len(box.vertices), 4)))
    assert appearance_spread(spotted) > 10.0
    sphere = trimesh.creation.uv_sphere(radius=0.05)
    image = Image.fromarray(rng.integers(0, 255, (64, 64, 3), dtype=np.uint8))
    uv = np.c_[np.arctan2(sphere.vertices[:, 1], sphere.vertices[:, 0]) / (2 * np.pi) + 0.5,
               sphere.vertices[:, 2] / 0.1 + 0.5]
    sphere.visual = trimesh.visual.TextureVisuals(uv=uv, image=image)
    assert appearance_spread(sphere) > 10.0
