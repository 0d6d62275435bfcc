"""MSSD and MSPD: known answers and the definition written out as a plain loop."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cir.eval.pose_error import mspd, mssd
from cir.geometry.symmetry import symmetries

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
IDENTITY = [{"R": np.eye(3), "t": np.zeros((3, 1))}]
CYLINDER = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
BOX = {"symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1],
                               [1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 10, 0, 0, 0, 1]]}


def _points(seed=0, n=300):
    return np.random.default_rng(seed).normal(size=(n, 3)) * [30.0, 20.0, 50.0]


def _gt(seed=1):
    return Rotation.random(random_state=seed).as_matrix(), np.array([[15.0], [-30.0], [650.0]])


def _reference(R_e, t_e, R_g, t_g, pts, syms, K=None):
    """The definition: min over symmetries of the max point distance (3D or projected)."""
    best = math.inf
    for s in syms:
        R_gs, t_gs = R_g @ s["R"], R_g @ s["t"] + t_g
        worst = 0.0
        for p in pts:
            a = R_e @ p[:, None] + t_e
            b = R_gs @ p[:, None] + t_gs
            if K is not None:
                a, b = K @ a, K @ b
                a, b = a[:2] / a[2], b[:2] / b[2]
            worst = max(worst, float(np.linalg.norm(a - b)))
        best = min(best, worst)
    return best


def test_identical_poses_give_zero():
    R, t = _gt()
    pts = _points()
    syms = symmetries(BOX)
    assert mssd(R, t, R, t, pts, syms) == 0.0
    assert mspd(R, t, R, t, K, pts, syms) == 0.0


@pytest.mark.parametrize("shift", [0.5, 7.0, 123.0])
def test_pure_translation_gives_its_length(shift):
    R, t = _gt()
    direction = np.array([[2.0], [-1.0], [2.0]]) / 3.0
    assert mssd(R, t + shift * direction, R, t, _points(), IDENTITY) == pytest.approx(shift, rel=1e-12)


def test_translation_along_symmetry_axis_is_not_forgiven():
    # Shifting a cylinder along its own axis is a real error, whatever the rotation about it.
    R, t = _gt()
    err = mssd(R, t + R @ np.array([[0.0], [0.0], [4.0]]), R, t, _points(), symmetries(CYLINDER))
    assert err == pytest.approx(4.0, rel=1e-9)


def test_mspd_of_a_fronto_parallel_shift():
    # Points on a plane at depth z, shifted by dx: every projection moves by fx * dx / z.
    pts = np.c_[np.random.default_rng(3).uniform(-40, 40, size=(100, 2)), np.zeros(100)]
    t = np.array([[0.0], [0.0], [500.0]])
    err = mspd(np.eye(3), t + [[5.0], [0.0], [0.0]], np.eye(3), t, K, pts, IDENTITY)
    assert err == pytest.approx(K[0, 0] * 5.0 / 500.0, rel=1e-12)


@pytest.mark.parametrize("info, k", [(BOX, 1), (BOX, 2), (CYLINDER, 77), (CYLINDER, 157)])
def test_pose_rotated_by_a_symmetry_has_zero_error(info, k):
    syms = symmetries(info)
    R_g, t_g = _gt()
    s = syms[k]
    R_e, t_e = R_g @ s["R"], R_g @ s["t"] + t_g
    pts = _points()
    assert mssd(R_e, t_e, R_g, t_g, pts, syms) == pytest.approx(0.0, abs=1e-9)
    assert mspd(R_e, t_e, R_g, t_g, K, pts, syms) == pytest.approx(0.0, abs=1e-9)
    # ... and without the symmetries it is a large error.
    assert mssd(R_e, t_e, R_g, t_g, pts, IDENTITY) > 10.0


@pytest.mark.parametrize("seed", range(4))
def test_matches_the_definition(seed):
    rng = np.random.default_rng(seed)
    syms = symmetries({**BOX, **CYLINDER}, max_sym_disc_step=0.3)  # 3 x 11 symmetries
    pts = _points(seed, n=40)
    R_g, t_g = _gt(seed)
    R_e = Rotation.from_rotvec(rng.normal(size=3) * 0.5).as_matrix() @ R_g
    t_e = t_g + rng.normal(size=(3, 1)) * 20
    assert mssd(R_e, t_e, R_g, t_g, pts, syms) == pytest.approx(_reference(R_e, t_e, R_g, t_g, pts, syms), rel=1e-12)
    assert mspd(R_e, t_e, R_g, t_g, K, pts, syms) == pytest.approx(
        _reference(R_e, t_e, R_g, t_g, pts, syms, K), rel=1e-12)


def test_many_symmetries_are_chunked_without_changing_the_result(monkeypatch):
    import cir.eval.pose_error as pe

    syms = symmetries(CYLINDER)
    R_g, t_g = _gt()
    R_e = Rotation.from_rotvec([0.1, 0.2, -0.1]).as_matrix() @ R_g
    pts = _points()
    whole = (mssd(R_e, t_g + 3, R_g, t_g, pts, syms), mspd(R_e, t_g + 3, R_g, t_g, K, pts, syms))
    monkeypatch.setattr(pe, "_CHUNK", 1000)  # 3 symmetries per chunk
    assert (mssd(R_e, t_g + 3, R_g, t_g, pts, syms), mspd(R_e, t_g + 3, R_g, t_g, K, pts, syms)) == whole


@pytest.mark.parametrize("R_bad", [
    np.full((3, 3), np.nan),
    np.diag([1.0, 1.0, 1.5]),            # not orthonormal
    np.diag([1.0, 1.0, -1.0]),           # a reflection
])
def test_invalid_estimate_is_a_miss_with_a_warning(R_bad):
    R, t = _gt()
    with pytest.warns(RuntimeWarning, match="counted as a miss"):
        assert mssd(R_bad, t, R, t, _points(), IDENTITY) == math.inf
    with pytest.warns(RuntimeWarning, match="counted as a miss"):
        assert mspd(R_bad, t, R, t, K, _points(), IDENTITY) == math.inf


def test_nan_translation_is_a_miss():
    R, t = _gt()
    with pytest.warns(RuntimeWarning, match="t is not finite"):
        assert mssd(R, t * np.nan, R, t, _points(), IDENTITY) == math.inf


def test_printed_rotation_is_accepted():
    # BOP results often print R with 6 decimals: still a rotation.
    R, t = _gt()
    assert mssd(np.round(R, 6), t, R, t, _points(), IDENTITY) < 0.01
