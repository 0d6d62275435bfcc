"""Batched torch MSSD / MSPD equal the per-pose functions."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from cir.eval.batched import farthest_point_subset, mspd_batched, mssd_batched
from cir.eval.pose_error import mspd, mssd
from cir.geometry.symmetry import symmetries

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
SYMMETRY_CASES = {
    "none": {},
    "discrete": {"symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1],
                                         [1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 12, 0, 0, 0, 1]]},
    "continuous": {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 3, 0]}]},
    "both": {"symmetries_discrete": [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]],
             "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]},
}


def _poses(n, seed, spread):
    rng = np.random.default_rng(seed)
    R_g = Rotation.random(n, random_state=seed).as_matrix()
    t_g = np.c_[rng.uniform(-100, 100, (n, 2)), rng.uniform(400, 900, n)]
    R_e = Rotation.from_rotvec(rng.normal(size=(n, 3)) * spread).as_matrix() @ R_g
    t_e = t_g + rng.normal(size=(n, 3)) * 15 * spread
    return R_e, t_e, R_g, t_g


def _points(seed, n=400):
    # An elongated, nearly rotation-symmetric cloud: many symmetries with close bounds.
    return np.random.default_rng(seed).normal(size=(n, 3)) * [25.0, 24.0, 60.0]


@pytest.mark.parametrize("case", list(SYMMETRY_CASES))
@pytest.mark.parametrize("spread", [0.02, 0.5, 3.0])
def test_batched_equals_per_pose(case, spread):
    syms = symmetries(SYMMETRY_CASES[case], max_sym_disc_step=0.05)
    pts = _points(1)
    R_e, t_e, R_g, t_g = _poses(12, 2, spread)
    loop_s = [mssd(R_e[i], t_e[i][:, None], R_g[i], t_g[i][:, None], pts, syms) for i in range(12)]
    loop_p = [mspd(R_e[i], t_e[i][:, None], R_g[i], t_g[i][:, None], K, pts, syms) for i in range(12)]
    np.testing.assert_allclose(mssd_batched(R_e, t_e, R_g, t_g, pts, syms).numpy(), loop_s, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(mspd_batched(R_e, t_e, R_g, t_g, K, pts, syms).numpy(), loop_p, rtol=1e-10, atol=1e-9)


@pytest.mark.parametrize("coarse", [1, 8, 64])
def test_pruning_does_not_change_the_minimum(monkeypatch, coarse):
    # A nearly rotation-symmetric object: many symmetries have close values, so
    # every pruning level is exercised; the result must still be the exact minimum.
    import cir.eval.batched as b

    monkeypatch.setattr(b, "_COARSE", coarse)
    syms = symmetries(SYMMETRY_CASES["both"], max_sym_disc_step=0.05)
    rng = np.random.default_rng(3)
    phi = rng.uniform(0, 2 * np.pi, 300)
    pts = np.c_[40 * np.cos(phi), (40 + rng.normal(size=300) * 0.5) * np.sin(phi), rng.uniform(-30, 30, 300)]
    R_e, t_e, R_g, t_g = _poses(15, 4, 0.3)
    want_s = [mssd(R_e[i], t_e[i], R_g[i], t_g[i], pts, syms) for i in range(15)]
    want_p = [mspd(R_e[i], t_e[i], R_g[i], t_g[i], K, pts, syms) for i in range(15)]
    np.testing.assert_allclose(mssd_batched(R_e, t_e, R_g, t_g, pts, syms).numpy(), want_s, rtol=1e-12)
    np.testing.assert_allclose(mspd_batched(R_e, t_e, R_g, t_g, K, pts, syms).numpy(), want_p, rtol=1e-12)


def test_small_chunks_give_the_same_values(monkeypatch):
    import cir.eval.batched as b

    syms = symmetries(SYMMETRY_CASES["continuous"], max_sym_disc_step=0.05)
    pts = _points(5, n=100)
    R_e, t_e, R_g, t_g = _poses(9, 6, 0.4)
    whole = mssd_batched(R_e, t_e, R_g, t_g, pts, syms)
    monkeypatch.setattr(b, "_BUDGET", 2000)
    torch.testing.assert_close(mssd_batched(R_e, t_e, R_g, t_g, pts, syms), whole, rtol=0, atol=0)


def test_identical_and_symmetric_poses_are_zero():
    syms = symmetries(SYMMETRY_CASES["continuous"])
    R_e, t_e, R_g, t_g = _poses(5, 7, 0.0)
    s = syms[100]
    R_sym = R_g @ s["R"]
    t_sym = t_g + (R_g @ s["t"])[..., 0]
    pts = _points(8)
    for R, t in ((R_g, t_g), (R_sym, t_sym)):
        assert mssd_batched(R, t, R_g, t_g, pts, syms).abs().max() < 1e-9
        assert mspd_batched(R, t, R_g, t_g, K, pts, syms).abs().max() < 1e-9


def test_per_pose_cameras_and_column_translations():
    syms = symmetries(SYMMETRY_CASES["discrete"])
    pts = _points(9, n=50)
    R_e, t_e, R_g, t_g = _poses(3, 10, 0.2)
    Ks = np.stack([K, K * [[2], [2], [1]], K])
    got = mspd_batched(R_e, t_e[..., None], R_g, t_g[..., None], Ks, pts, syms).numpy()
    want = [mspd(R_e[i], t_e[i], R_g[i], t_g[i], Ks[i], pts, syms) for i in range(3)]
    np.testing.assert_allclose(got, want, rtol=1e-10)


def test_invalid_poses_are_misses_with_one_warning():
    syms = symmetries({})
    R_e, t_e, R_g, t_g = _poses(4, 11, 0.1)
    R_e[1] = np.nan
    R_e[2] = np.diag([1.0, 1.0, 2.0])
    t_e[3] = np.inf
    with pytest.warns(RuntimeWarning, match=r"3 pose\(s\).*\[1, 2, 3\]"):
        got = mssd_batched(R_e, t_e, R_g, t_g, _points(12), syms).numpy()
    assert np.isinf(got[1:]).all() and np.isfinite(got[0])


def test_shape_mismatch_is_reported():
    R_e, t_e, R_g, t_g = _poses(4, 13, 0.1)
    with pytest.raises(ValueError, match="4 estimates but 3 ground-truth"):
        mssd_batched(R_e, t_e, R_g[:3], t_g[:3], _points(1), symmetries({}))


def test_empty_batch():
    out = mssd_batched(np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3)),
                       _points(1), symmetries({}))
    assert out.shape == (0,)


def test_farthest_point_subset_is_spread_and_deterministic():
    pts = _points(14)
    idx = farthest_point_subset(pts, 16)
    assert len(set(idx.tolist())) == 16
    assert (idx == farthest_point_subset(pts, 16)).all()
    far = np.linalg.norm(pts - pts.mean(0), axis=1).argmax()
    assert idx[0] == far
    assert math.isclose(len(farthest_point_subset(pts[:5], 16)), 5)


def test_pose_chunks_give_the_same_values(monkeypatch):
    import cir.eval.batched as b

    syms = symmetries(SYMMETRY_CASES["both"], max_sym_disc_step=0.1)
    pts = _points(15, n=120)
    R_e, t_e, R_g, t_g = _poses(10, 16, 0.3)
    whole = (mssd_batched(R_e, t_e, R_g, t_g, pts, syms), mspd_batched(R_e, t_e, R_g, t_g, K, pts, syms))
    monkeypatch.setattr(b, "_POSE_MEMORY", 3 * 120 * 3)  # three poses per chunk
    chunked = (mssd_batched(R_e, t_e, R_g, t_g, pts, syms), mspd_batched(R_e, t_e, R_g, t_g, K, pts, syms))
    for a, c in zip(whole, chunked):
        torch.testing.assert_close(a, c, rtol=0, atol=0)
