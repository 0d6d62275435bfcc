"""VSD on rendered depth maps with occluders and holes, against a per-pixel reading of the rule."""
from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from cir.eval.render_adapter import DepthRenderer
from cir.eval.vsd import depth_to_distance, sphere_projections_overlap, vsd, vsd_from_depths

W, H = 64, 48
K = np.array([[80.0, 0.0, 31.5], [0.0, 80.0, 23.5], [0.0, 0.0, 1.0]])
TAUS = [0.05, 0.1, 0.2, 0.3, 0.5]
DIAMETER = 90.0


@pytest.fixture(scope="module")
def renderer():
    meshes = {1: trimesh.creation.box((0.06, 0.04, 0.05)), 9: trimesh.creation.box((0.03, 0.08, 0.01))}
    return DepthRenderer.from_objects(meshes, W, H)


def _Rt(rotvec, t_mm):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(rotvec).as_matrix(), np.asarray(t_mm, dtype=np.float64).reshape(3, 1)


def _scene_depth(renderer, R_g, t_g, occluder_t, holes_seed):
    """Test depth: object at the GT pose, an occluder in front, sensor holes."""
    obj = renderer.render_object(1, R_g, t_g, *K[[0, 1, 0, 1], [0, 1, 2, 2]])["depth"]
    occ = renderer.render_object(9, np.eye(3), np.asarray(occluder_t, float).reshape(3, 1),
                                 *K[[0, 1, 0, 1], [0, 1, 2, 2]])["depth"]
    depth = np.where((occ > 0) & ((obj == 0) | (occ < obj)), occ, obj)
    background = 800.0 + 5.0 * np.arange(W)[None, :] * np.ones((H, 1))
    depth = np.where(depth > 0, depth, background).astype(np.float32)
    holes = np.random.default_rng(holes_seed).random((H, W)) < 0.15
    depth[holes] = 0  # missing sensor depth counts as visible
    return depth


def _reference(depth_est, depth_gt, depth_test, delta, taus, diameter):
    """The BOP19 rule pixel by pixel, in plain Python."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]

    def dist(d, x, y):
        X, Y = (x - cx) * d / fx, (y - cy) * d / fy
        return math.sqrt(X * X + Y * Y + d * d)

    union = inter_count = 0
    costs = [0] * len(taus)
    for y in range(H):
        for x in range(W):
            dt, dg, de = (dist(float(m[y, x]), x, y) for m in (depth_test, depth_gt, depth_est))
            vis_g = dg > 0 and (dt == 0 or dg - dt <= delta)
            vis_e = de > 0 and (dt == 0 or de - dt <= delta or vis_g)
            if vis_g or vis_e:
                union += 1
            if vis_g and vis_e:
                inter_count += 1
                for k, tau in enumerate(taus):
                    costs[k] += abs(dg - de) / diameter >= tau
    if union == 0:
        return [1.0] * len(taus)
    return [(c + union - inter_count) / union for c in costs]


CASES = [
    # (estimate rotvec, estimate t, occluder t): small and large errors, with and without occlusion
    ((0.0, 0.0, 0.0), (0, 0, 400), (12, 0, 330)),
    ((0.05, -0.1, 0.02), (4, -3, 405), (12, 0, 330)),
    ((0.3, 0.2, -0.4), (-10, 8, 430), (-8, 5, 350)),
    ((0.0, 0.0, 0.0), (25, 0, 400), (100, 100, 330)),  # occluder out of view
    ((0.0, 0.0, 0.0), (0, 0, 520), (0, 0, 330)),       # estimate behind, mostly occluded
]


@pytest.mark.parametrize("rotvec, t_e, occ", CASES)
def test_vsd_matches_the_per_pixel_rule(renderer, rotvec, t_e, occ):
    R_g, t_g = _Rt((0.2, -0.3, 0.1), (0, 0, 400))
    R_e, t_e = _Rt(np.add((0.2, -0.3, 0.1), rotvec), t_e)
    depth_test = _scene_depth(renderer, R_g, t_g, occ, holes_seed=len(str(occ)))
    got = vsd(R_e, t_e, R_g, t_g, depth_test, K, 15.0, TAUS, True, DIAMETER, renderer, 1)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    d_e = renderer.render_object(1, R_e, t_e, fx, fy, cx, cy)["depth"]
    d_g = renderer.render_object(1, R_g, t_g, fx, fy, cx, cy)["depth"]
    assert (d_g > 0).sum() > 100  # the object is really in the picture
    want = _reference(d_e, d_g, depth_test, 15.0, TAUS, DIAMETER)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_correct_pose_is_zero_even_where_occluded(renderer):
    R_g, t_g = _Rt((0.2, -0.3, 0.1), (0, 0, 400))
    depth_test = _scene_depth(renderer, R_g, t_g, (12, 0, 330), holes_seed=3)
    assert vsd(R_g, t_g, R_g, t_g, depth_test, K, 15.0, TAUS, True, DIAMETER, renderer, 1) == [0.0] * len(TAUS)


def test_empty_union_is_one_and_cost_types():
    empty = np.zeros((H, W), np.float32)
    assert vsd_from_depths(empty, empty, empty, K, 15, TAUS, True, 1.0) == [1.0] * len(TAUS)
    # Two fronto-parallel planes 10 mm apart over the whole image, no test depth (all visible).
    d_g, d_e = np.full((H, W), 500.0, np.float32), np.full((H, W), 510.0, np.float32)
    dist_gap = depth_to_distance(d_e, K) - depth_to_distance(d_g, K)  # >= 10 mm off-centre
    step = vsd_from_depths(d_e, d_g, empty, K, 15, [9.0, 10.0, 50.0], False, 1.0)
    assert step == [1.0, 1.0, 0.0]
    lin = vsd_from_depths(d_e, d_g, empty, K, 15, [50.0], False, 1.0, cost_type="tlinear")
    assert lin[0] == pytest.approx(float(np.mean(dist_gap / 50.0)))
    with pytest.raises(ValueError, match="cost_type"):
        vsd_from_depths(d_e, d_g, empty, K, 15, [1.0], False, 1.0, cost_type="hinge")


def test_distance_not_z():
    d = np.full((H, W), 100.0, np.float32)
    dist = depth_to_distance(d, K)
    y, x = 0, 0
    assert dist[y, x] == pytest.approx(100.0 * math.sqrt(1 + ((x - K[0, 2]) / K[0, 0]) ** 2 + ((y - K[1, 2]) / K[1, 1]) ** 2))
    assert dist.min() >= 100.0


def test_invalid_pose_gives_one_with_a_warning(renderer):
    R_g, t_g = _Rt((0, 0, 0), (0, 0, 400))
    with pytest.warns(RuntimeWarning, match="counted as a miss"):
        got = vsd(np.full((3, 3), np.nan), t_g, R_g, t_g, np.zeros((H, W)), K, 15, TAUS, True, DIAMETER, renderer, 1)
    assert got == [1.0] * len(TAUS)


def test_sphere_projection_overlap():
    assert sphere_projections_overlap(50, [0, 0, 500], [60, 0, 500])
    assert not sphere_projections_overlap(50, [0, 0, 500], [100, 0, 500])  # touching is not overlapping
    assert not sphere_projections_overlap(50, [0, 0, 0], [0, 0, 500])


def test_render_adapter_units(renderer):
    depth = renderer.render_object(1, np.eye(3), np.array([[0.0], [0.0], [400.0]]), *K[[0, 1, 0, 1], [0, 1, 2, 2]])["depth"]
    assert depth.shape == (H, W)
    assert depth[H // 2, W // 2] == pytest.approx(375.0, abs=0.01)  # front face at 400 - 25 mm
