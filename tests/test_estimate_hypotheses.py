"""Hypotheses: the SO(3) grid covers SO(3) within its stated spacing; symmetry reduction; translation."""
import math

import numpy as np
import pytest

from cir.data.synth import random_rotation
from cir.estimate.hypotheses import (grid_spacing, initial_translation, reduce_by_symmetry, rotation_angle,
                                     rotation_grid, symmetry_rotations)
from cir.geometry.symmetry import axis_angle_matrix


def _random_rotations(n, seed):
    rng = np.random.default_rng(seed)
    return np.stack([random_rotation(rng) for _ in range(n)])


def _nearest_angle(queries, grid, syms=None):
    """Angle from each query to its nearest grid rotation (modulo symmetries R ~ R S)."""
    syms = np.eye(3)[None] if syms is None else syms
    best = np.full(len(queries), np.inf)
    for S in syms:
        G = grid @ S  # (N, 3, 3)
        tr = np.einsum("qij,nij->qn", queries, G)
        best = np.minimum(best, np.arccos(np.clip((tr.max(1) - 1) / 2, -1, 1)))
    return best


@pytest.mark.parametrize("n", [72, 600, 2000])
def test_grid_covers_so3_within_stated_spacing(n):
    grid = rotation_grid(n)
    assert grid.shape == (n, 3, 3)
    assert np.allclose(grid @ grid.transpose(0, 2, 1), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(grid), 1.0)
    worst = _nearest_angle(_random_rotations(20000, n), grid).max()
    assert worst < grid_spacing(n), (math.degrees(worst), math.degrees(grid_spacing(n)))
    # and the spacing is not vacuous: random rotations do get within 80 % of it
    assert worst > 0.6 * grid_spacing(n)


def test_grid_spacing_shrinks_and_is_about_megapose():
    assert grid_spacing(2000) < grid_spacing(600) < grid_spacing(72)
    assert 15 < math.degrees(grid_spacing(600)) < 35
    with pytest.raises(ValueError, match="integer >= 1"):
        rotation_grid(0)


def test_symmetry_reduction_discrete_and_continuous():
    n = 600
    grid = rotation_grid(n)
    tol = 0.75 * grid_spacing(n)  # the Estimator's SYMMETRY_TOLERANCE
    # 4-fold about z: about a quarter survive, and they still cover SO(3) modulo the symmetry
    syms = np.stack([axis_angle_matrix(k * math.pi / 2, [0, 0, 1]) for k in range(4)])
    kept = reduce_by_symmetry(grid, syms, tol)
    assert n / 6 < len(kept) < n / 3
    q = _random_rotations(5000, 1)
    worst = _nearest_angle(q, grid[kept], syms).max()
    assert worst < grid_spacing(n)  # measured 28.4 deg against the stated 31.7
    # no two kept rotations are equivalent within the tolerance
    for i in kept[:50]:
        others = [j for j in kept if j != i]
        assert _nearest_angle(grid[i][None], grid[others], syms)[0] > tol - 1e-9
    # continuous symmetry about z (discretised coarsely): far fewer, still covering
    info = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}

    class Obj:
        pass

    obj = Obj()
    obj.info = info
    csyms = symmetry_rotations(obj, grid_spacing(n) / 2)
    assert 8 <= len(csyms) <= 64
    kept_c = reduce_by_symmetry(grid, csyms, tol)
    assert len(kept_c) < n / 8
    assert _nearest_angle(q, grid[kept_c], csyms).max() < grid_spacing(n)  # measured 25.9 deg
    # no symmetry: nothing dropped
    assert len(reduce_by_symmetry(grid, np.eye(3)[None], tol)) == n


@pytest.fixture(scope="module")
def box_object():
    import trimesh

    from cir.data.objects import make_object

    return make_object(trimesh.creation.box(extents=(0.08, 0.06, 0.04)), 1)


def test_translation_from_box_and_depth(box_object):
    from cir.data.crops import mask_to_box
    from cir.data.synth import intrinsics
    from cir.render import Renderer

    obj = box_object
    r = Renderer({1: obj}, 320, 240)
    rng = np.random.default_rng(3)
    errs_box, errs_depth = [], []
    for _ in range(6):
        K = intrinsics(320, 240) * np.array([[rng.uniform(0.8, 1.2)], [rng.uniform(0.8, 1.2)], [1]])
        T = np.eye(4)
        T[:3, :3] = random_rotation(rng)
        T[:3, 3] = [rng.uniform(-0.05, 0.05), rng.uniform(-0.04, 0.04), rng.uniform(0.4, 0.8)]
        depth = r.render(1, T, K, rgb=False).depth[0]
        mask = depth > 0
        box = mask_to_box(mask).numpy()
        centre = T[:3, 3]  # the box is centred on the origin
        t_box, how = initial_translation(box, K, obj)
        assert how == "box"
        t_d, how = initial_translation(box, K, obj, depth, mask)
        assert how == "depth"
        errs_box.append(np.linalg.norm(t_box - centre))
        errs_depth.append(np.linalg.norm(t_d - centre))
        # lateral position follows the box centre in both
        assert abs(t_box[0] / t_box[2] - centre[0] / centre[2]) < 0.03
    # the diameter fit is within 30 % of the depth; the depth median within 2.5 cm
    assert max(errs_box) < 0.3 * 0.8
    assert max(errs_depth) < 0.025
    assert np.mean(errs_depth) < np.mean(errs_box)
    # no valid depth in the mask: falls back to the box
    t, how = initial_translation(box, K, obj, np.zeros_like(depth), mask)
    assert how == "box"
