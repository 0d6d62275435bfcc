"""Symmetry transformations: the BOP rule, checked on properties with known answers."""
from __future__ import annotations

import math

import numpy as np
import pytest

from cir.geometry.symmetry import axis_angle_matrix, symmetries

FLIP_X = [1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 5, 0, 0, 0, 1]  # 180 deg about x, then +5 mm in z


def _is_rotation(R):
    return np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)


def test_no_symmetry_gives_identity_only():
    out = symmetries({"diameter": 10.0})
    assert len(out) == 1
    assert np.array_equal(out[0]["R"], np.eye(3))
    assert out[0]["t"].shape == (3, 1) and not out[0]["t"].any()


def test_discrete_listed_after_identity():
    out = symmetries({"symmetries_discrete": [FLIP_X]})
    assert len(out) == 2
    assert np.allclose(out[1]["R"], np.diag([1.0, -1.0, -1.0]))
    assert np.allclose(out[1]["t"], [[0], [0], [5]])


@pytest.mark.parametrize("step, count", [(0.01, 315), (0.1, 32), (math.pi / 4, 4)])
def test_continuous_count_is_ceil_pi_over_step(step, count):
    out = symmetries({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}, step)
    assert len(out) == count
    angles = [math.atan2(s["R"][1, 0], s["R"][0, 0]) % (2 * math.pi) for s in out]
    assert np.allclose(angles, 2 * math.pi * np.arange(count) / count)
    assert all(_is_rotation(s["R"]) for s in out)


def test_continuous_rotation_keeps_offset_axis_fixed():
    offset = np.array([3.0, -2.0, 7.0])
    axis = np.array([1.0, 2.0, 2.0])
    out = symmetries({"symmetries_continuous": [{"axis": axis.tolist(), "offset": offset.tolist()}]}, 0.5)
    for s in out:
        for p in (offset, offset + 4 * axis):  # points on the axis don't move
            assert np.allclose(s["R"] @ p[:, None] + s["t"], p[:, None])


def test_discrete_composed_with_continuous_in_order():
    info = {
        "symmetries_discrete": [FLIP_X],
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
    }
    out = symmetries(info, 0.5)
    n = math.ceil(math.pi / 0.5)
    assert len(out) == 2 * n
    cont = symmetries({"symmetries_continuous": info["symmetries_continuous"]}, 0.5)
    for k in range(n):  # identity block first, then the flip, continuous applied last
        assert np.allclose(out[k]["R"], cont[k]["R"])
        assert np.allclose(out[n + k]["R"], cont[k]["R"] @ np.diag([1.0, -1.0, -1.0]))
        assert np.allclose(out[n + k]["t"], cont[k]["R"] @ np.array([[0], [0], [5.0]]))


def test_several_continuous_axes_are_concatenated():
    info = {"symmetries_continuous": [
        {"axis": [0, 0, 1], "offset": [0, 0, 0]},
        {"axis": [1, 0, 0], "offset": [0, 0, 0]},
    ]}
    out = symmetries(info, 0.5)
    n = math.ceil(math.pi / 0.5)
    assert len(out) == 2 * n
    assert np.allclose(out[n + 1]["R"], axis_angle_matrix(2 * math.pi / n, [1, 0, 0]))


def test_axis_angle_matrix_right_handed():
    R = axis_angle_matrix(math.pi / 2, [0, 0, 2])
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0])


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="symmetries_discrete\\[0\\]"):
        symmetries({"symmetries_discrete": [[1, 0, 0]]})
    with pytest.raises(ValueError, match="axis"):
        symmetries({"symmetries_continuous": [{"axis": [0, 0, 0], "offset": [0, 0, 0]}]})
    with pytest.raises(ValueError, match="max_sym_disc_step"):
        symmetries({}, 0.0)


def test_nearest_symmetric_keeps_a_sequence_of_poses_continuous():
    from cir.geometry.symmetry import nearest_symmetric

    syms = np.stack([np.eye(4)] + [np.eye(4) for _ in range(3)])
    for k, angle in enumerate((np.pi / 2, np.pi, 3 * np.pi / 2), start=1):
        syms[k, :3, :3] = axis_angle_matrix(angle, [0, 0, 1])  # a square prism about z
    reference = np.eye(4)
    reference[:3, :3] = axis_angle_matrix(0.3, [1, 2, 3])
    reference[:3, 3] = [0.1, 0.0, 0.7]
    small = np.eye(4)
    small[:3, :3] = axis_angle_matrix(0.02, [0, 1, 0])
    flipped = small @ reference @ np.linalg.inv(syms[2])  # the refiner jumped to the twin a half turn away
    points = np.random.default_rng(0).normal(size=(50, 3)) * 0.05
    for pts in (None, points):
        out = nearest_symmetric(flipped, reference, syms, pts)
        np.testing.assert_allclose(out, small @ reference, atol=1e-12)  # the twin of the jump, near the last pose
    np.testing.assert_allclose(nearest_symmetric(flipped, reference, syms[:1]), flipped)  # no symmetry: as it is
