"""Tracking metrics (cir.eval.tracking): ADD, ADD-S, their AUC to 10 cm, and frames to recover."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from cir.eval.tracking import add_error, adds_error, auc, tracking_scores


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_add_and_adds_of_a_shift_and_of_a_symmetric_turn():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(400, 3)) * 0.05
    I, t = np.eye(3), np.array([0.0, 0.0, 0.5])
    assert add_error(I, t, I, t, pts) == 0.0 and adds_error(I, t, I, t, pts) == 0.0
    shift = np.array([0.003, 0.004, 0.0])  # 5 mm
    assert add_error(I, t + shift, I, t, pts) == pytest.approx(0.005)
    assert adds_error(I, t + shift, I, t, pts) <= 0.005 + 1e-12
    # a ring of points about z: a turn about z moves every point (ADD) onto another (ADD-S ~ 0)
    a = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    ring = np.stack([0.05 * np.cos(a), 0.05 * np.sin(a), np.zeros_like(a)], 1)
    turned = _rot_z(np.pi / 3)
    assert add_error(turned, t, I, t, ring) == pytest.approx(0.05, rel=1e-6)  # chord of 60 deg = radius
    assert adds_error(turned, t, I, t, ring) < 1e-9


def test_auc_is_the_area_under_the_accuracy_curve():
    assert auc([0.0, 0.0]) == 1.0 and auc([np.inf]) == 0.0 and auc([]) == 0.0
    assert auc([0.05]) == pytest.approx(0.5) and auc([0.2, np.nan]) == 0.0
    rng = np.random.default_rng(1)
    errors = np.concatenate([rng.exponential(0.03, 300), [np.inf] * 20])
    thresholds = np.linspace(0, 0.1, 200001)[1:]
    curve = (errors[None, :] < thresholds[:, None]).mean(1)
    assert auc(errors) == pytest.approx(curve.mean(), abs=1e-4)
    with pytest.raises(ValueError, match="max_error must be > 0"):
        auc([0.1], max_error=0)


@dataclass
class _Inst:
    obj_id: int
    pose: np.ndarray
    visib_fract: float
    gt_id: int = 0


@dataclass
class _Image:
    instances: list


@dataclass
class _Obj:
    points: np.ndarray
    diameter: float
    is_symmetric: bool = False


@dataclass
class _Est:
    scene_id: int
    im_id: int
    obj_id: int
    pose: np.ndarray


@dataclass
class _Sequence:
    """One scene of five frames; object 1 leaves the view in frame 1 and comes back in frame 2."""

    frames: dict = field(default_factory=dict)

    @property
    def image_keys(self):
        return [(1, i) for i in sorted(self.frames)]

    def image(self, scene_id, im_id):
        return self.frames[im_id]

    def load_objects(self, n_points=1000):
        rng = np.random.default_rng(2)
        return {1: _Obj(rng.normal(size=(200, 3)) * 0.03, 0.1), 2: _Obj(rng.normal(size=(200, 3)) * 0.03, 0.1)}


def _pose(x: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, 0.0, 0.6]
    return T


def test_tracking_scores_count_lost_frames_and_the_frames_to_recover():
    ds = _Sequence()
    visib = [1.0, 0.0, 0.8, 0.9, 1.0]
    for i, v in enumerate(visib):
        ds.frames[i] = _Image([_Inst(1, _pose(0.01 * i), v), _Inst(2, _pose(-0.1), 1.0)])
    ests = []
    for i in range(5):
        ests.append(_Est(1, i, 2, _pose(-0.1)))  # object 2: exact in every frame
        if i == 1:
            continue  # object 1 out of view: no row (and not scored)
        off = 0.05 if i in (2, 3) else 0.0  # back in view wrong for two frames, then right
        ests.append(_Est(1, i, 1, _pose(0.01 * i + off)))
    scores = tracking_scores(ds, ests)
    assert scores.frames == 9 and scores.missing == 0  # object 1's hidden frame is not scored
    assert scores.per_object[2]["auc_add"] == 1.0 and scores.per_object[2]["frames"] == 5
    assert scores.per_object[1]["auc_add"] == pytest.approx((1 + 0.5 + 0.5 + 1) / 4)
    assert [(r["obj_id"], r["im_id"], r["frames"]) for r in scores.recoveries] == [(1, 2, 2)]
    # without the rows of frame 4, object 1 never recovers and that frame counts as lost
    scores = tracking_scores(ds, [e for e in ests if not (e.im_id == 4 and e.obj_id == 1)])
    assert scores.missing == 1 and scores.recoveries[0]["frames"] is None
    assert scores.to_json()["recovered"] == 0 and scores.to_json()["returns"] == 1


def test_add_s_scores_symmetric_objects_by_adds_and_the_others_by_add():
    """A symmetric object turned by its symmetry: right by ADD-S, wrong by ADD; ADD(-S) counts it right,
    and the same turn of an object without symmetries stays wrong."""
    ring = np.array([[np.cos(a), np.sin(a), 0.0] for a in np.linspace(0, 2 * np.pi, 64, endpoint=False)]) * 0.08
    turn = np.eye(4)
    turn[:3, :3] = [[-1, 0, 0], [0, -1, 0], [0, 0, 1]]  # half a turn about z: a symmetry of the ring
    for symmetric in (True, False):
        ds = _Sequence()
        ds.load_objects = lambda n_points=1000, s=symmetric: {1: _Obj(ring, 0.1, is_symmetric=s)}
        for i in range(3):
            ds.frames[i] = _Image([_Inst(1, _pose(0.0), 1.0)])
        scores = tracking_scores(ds, [_Est(1, i, 1, _pose(0.0) @ turn) for i in range(3)])
        assert scores.auc_adds == pytest.approx(1.0, abs=1e-6) and scores.auc_add == 0.0
        assert scores.auc_add_s == (pytest.approx(1.0, abs=1e-6) if symmetric else 0.0)
        assert scores.symmetric == ([1] if symmetric else [])
        assert scores.to_json()["auc_add_s"] == scores.auc_add_s
