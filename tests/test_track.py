"""cir.Tracker on a synthetic video: it follows, notices the object that leaves, and finds it again."""
from __future__ import annotations

import numpy as np
import pytest

import cir
from cir.eval.tracking import add_error
from cir.track.tracker import HOLD_UNSEEN
from conftest import synth_dataset

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    ds = synth_dataset(tmp_path_factory, "track", images=9, seed=4, width=320, height=240, num_procedural=6,
                       objects_per_image=(4, 4), video=True)
    return ds, [ds.image(1, i) for i in range(9)], cir.Objects(ds.load_objects())


def _detections(image):
    """Detections from the ground truth: the visible mask and its box, for objects in view."""
    out = []
    for inst in image.instances:
        if inst.visib_fract is None or inst.visib_fract < 0.3:
            continue
        m = image.mask_visib(inst.gt_id) > 0
        ys, xs = np.nonzero(m)
        out.append(cir.Detection(obj_id=inst.obj_id, box=(xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1), mask=m))
    return out


def test_the_tracker_follows_loses_the_leaving_object_and_finds_it_with_detections(video):
    ds, frames, objects = video
    refiner = cir.Refiner(model="dis", objects=objects)
    before = refiner.setup(False).config
    # DIS tracks; the shipped model re-acquires (DIS alone misses the partly hidden object coming back)
    estimator = cir.Estimator(objects=objects, refiner=cir.Refiner(objects=objects, preset="fast"))
    tracker = cir.Tracker(objects=objects, refiner=refiner, estimator=estimator)
    assert refiner.setup(False).config == before and tracker.refiner.config.outer_loops == 1  # a copy refines
    first = frames[0]
    state = tracker.start(first.rgb(), first.depth(), first.K, [i.obj_id for i in first.instances],
                          np.stack([i.pose for i in first.instances]))
    assert not state.lost.any()
    visib = np.array([[i.visib_fract for i in f.instances] for f in frames])
    leaver = int(np.argmin(visib[4]))
    errors, lost = [], []
    for f in frames[1:]:
        state = tracker.update(f.rgb(), f.depth(), f.K, detections=_detections(f))
        lost.append(state.lost.copy())
        for j, inst in enumerate(f.instances):
            if not state.lost[j] and j != leaver and inst.visib_fract > 0.5:
                pts = objects[inst.obj_id].points
                errors.append(add_error(state.poses[j][:3, :3], state.poses[j][:3, 3], inst.pose[:3, :3],
                                        inst.pose[:3, 3], pts))
    lost = np.array(lost)  # (8, M), frames 1..8
    out_of_view = visib[1:, leaver] < 0.05
    assert out_of_view.any() and lost[out_of_view, leaver].all()  # lost while out of view ...
    back = np.flatnonzero(~out_of_view & (np.arange(8) > np.flatnonzero(out_of_view).max()))
    assert back.size and not lost[back[-1], leaver]  # ... and tracked again once back, from the detections
    assert np.median(errors) < 0.01, np.median(errors)  # the others followed to within a centimetre
    assert set(state.timings) >= {"refine", "judge", "total"}


def test_bad_use_is_named(video):
    ds, frames, objects = video
    tracker = cir.Tracker(objects=objects, refiner=cir.Refiner(model="dis", objects=objects))
    f = frames[0]
    with pytest.raises(RuntimeError, match="update before Tracker.start"):
        tracker.update(f.rgb(), f.depth(), f.K)
    with pytest.raises(ValueError, match=r"obj_ids\[0\] = 99 is not among the objects"):
        tracker.start(f.rgb(), f.depth(), f.K, [99], np.eye(4)[None])
    with pytest.raises(ValueError, match="2 obj_ids but 1 poses"):
        tracker.start(f.rgb(), f.depth(), f.K, [1, 2], np.eye(4)[None])
    with pytest.raises(ValueError, match="motion must be one of"):
        cir.Tracker(objects=objects, refiner=cir.Refiner(model="dis", objects=objects), motion="kalman")
    with pytest.raises(ValueError, match="min_in_view must be a number in"):
        cir.Tracker(objects=objects, refiner=cir.Refiner(model="dis", objects=objects), min_in_view=2)
    with pytest.raises(ValueError, match="min_depth_support must be a number in"):
        cir.Tracker(objects=objects, refiner=cir.Refiner(model="dis", objects=objects), min_depth_support=-0.1)
    with pytest.raises(ValueError, match="max_step must be a positive number of diameters"):
        cir.Tracker(objects=objects, refiner=cir.Refiner(model="dis", objects=objects), max_step=0)
    with pytest.raises(ValueError, match="reacquire_schedule must be one of"):
        cir.Tracker(objects=objects, refiner=cir.Refiner(model="dis", objects=objects), reacquire_schedule="fast")
    with pytest.raises(ValueError, match="reacquire_score must be a number in"):
        cir.Tracker(objects=objects, refiner=cir.Refiner(model="dis", objects=objects), reacquire_score=1.5)
    with pytest.raises(ValueError, match=r"hold_unseen must be None or a number in \(0, 1\]"):
        cir.Tracker(objects=objects, refiner=cir.Refiner(model="dis", objects=objects), hold_unseen=0)


def test_re_acquisition_refines_on_the_schedule_it_is_told(video):
    _, _, objects = video
    base = cir.Refiner(model="dis", objects=objects)
    tracker = cir.Tracker(objects=objects, refiner=base)  # "auto": DIS re-acquires on the per-frame schedule
    assert tracker.estimator.refiner is tracker.refiner and tracker.estimator.refiner.config.outer_loops == 1
    full = cir.Tracker(objects=objects, refiner=base, reacquire_schedule="full")
    assert full.estimator.refiner is base
    learned = cir.Refiner(objects=objects)  # "auto": the learned model re-acquires with the whole funnel
    auto = cir.Tracker(objects=objects, refiner=learned).estimator
    assert auto.refiner is learned and auto.coarse is not None
    assert auto.refine_top == 4 and auto.accept_score is None and auto.fine_schedule is None
    assert auto.coarse_keep is None  # every hypothesis through all of DIS's loops
    track = cir.Tracker(objects=objects, refiner=learned, reacquire_schedule="track")
    assert track.estimator.refiner is track.refiner  # not the funnel's schedule either


def test_the_per_frame_schedule_follows_the_refiner(video):
    from cir.track import DIS_TRACK_SCHEDULE, RGB_TRACK_SCHEDULE, TRACK_SCHEDULE, default_schedule

    _, _, objects = video
    dis, learned = cir.Refiner(model="dis", objects=objects), cir.Refiner(objects=objects)
    assert default_schedule(dis) == DIS_TRACK_SCHEDULE == default_schedule(dis, "rgb")
    assert default_schedule(learned) == TRACK_SCHEDULE and default_schedule(learned, "rgb") == RGB_TRACK_SCHEDULE
    assert TRACK_SCHEDULE["num_views"] == 3 and RGB_TRACK_SCHEDULE["num_views"] == 7
    for refiner, fields, rgb_fields in ((dis, DIS_TRACK_SCHEDULE, DIS_TRACK_SCHEDULE),
                                        (learned, TRACK_SCHEDULE, RGB_TRACK_SCHEDULE)):
        copy = cir.Tracker(objects=objects, refiner=refiner).refiner
        for rgb_only, want in ((False, fields), (True, rgb_fields)):
            config = copy.setup(rgb_only).config
            assert all(getattr(config, k) == v for k, v in want.items()), (rgb_only, config)
    assert cir.Tracker(objects=objects, refiner=dis, schedule={"num_views": 7}).refiner.config.num_views == 7
    # given fields change the defaults, the others stay theirs
    changed = cir.Tracker(objects=objects, refiner=learned, schedule={"inner_loops": 5}).refiner
    configs = (changed.setup(False).config, changed.setup(True).config)
    assert [(c.outer_loops, c.num_views, c.inner_loops) for c in configs] == [(1, 3, 5), (1, 7, 5)]
    with pytest.raises(ValueError, match="mode"):
        default_schedule(learned, "depth")


def test_constant_velocity_applies_the_last_motion_again(video):
    from cir.track.tracker import TrackState

    ds, frames, objects = video
    tracker = cir.Tracker(objects=objects, refiner=cir.Refiner(model="dis", objects=objects), motion="constant_velocity")
    step = np.eye(4)
    step[:3, 3] = [0.01, 0.0, 0.0]
    c, s = np.cos(0.05), np.sin(0.05)
    step[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    before = np.eye(4)
    before[:3, 3] = [0.0, 0.0, 0.6]
    now = step @ before
    tracker.state = TrackState(1, [1], now[None], np.ones(1), np.zeros(1, bool))
    tracker._previous = before[None]
    np.testing.assert_allclose(tracker._predict([0])[0], step @ now, atol=1e-12)
    tracker.motion = None
    np.testing.assert_allclose(tracker._predict([0])[0], now)


def test_a_pose_behind_the_scene_is_lost_though_nothing_contradicts_it(video):
    """Pushed behind the surfaces the sensor sees, the render is occluded everywhere: no pixel
    contradicts it, and only the share the sensor confirms (its support) shows it is not there."""
    ds, frames, objects = video
    f = frames[0]
    tracker = cir.Tracker(objects=objects, refiner=cir.Refiner(model="dis", objects=objects))
    poses = np.stack([i.pose for i in f.instances])
    behind = poses.copy()
    behind[:, :3, 3] *= 1.0 + 1.0 / np.linalg.norm(behind[:, :3, 3], axis=1, keepdims=True)  # 1 m farther along the ray
    state = tracker.start(f.rgb(), f.depth(), f.K, [i.obj_id for i in f.instances], behind)
    for ev in state.evidence:
        assert ev.judged >= 20 and ev.contradicting == 0 and ev.depth_support < 0.05, ev
    assert state.lost.all()
    state = tracker.start(f.rgb(), f.depth(), f.K, [i.obj_id for i in f.instances], poses)
    assert not state.lost.any(), state.evidence


def test_a_refinement_that_jumps_farther_than_a_crop_sees_is_lost(video, monkeypatch):
    from types import SimpleNamespace

    ds, frames, objects = video
    # the depth checks off: this object may well land on a surface that agrees with it
    tracker = cir.Tracker(objects=objects, refiner=cir.Refiner(model="dis", objects=objects),
                          min_depth_agreement=0.0, min_depth_support=0.0)
    f0, f1 = frames[0], frames[1]
    ids = [i.obj_id for i in f0.instances]
    tracker.start(f0.rgb(), f0.depth(), f0.K, ids, np.stack([i.pose for i in f0.instances]))
    truth = np.stack([i.pose for i in f1.instances])
    jumped = truth.copy()
    jumped[0, 0, 3] += 1.5 * objects[ids[0]].diameter  # object 0 slid 1.5 diameters sideways in one frame

    def refine_checked(image, obj_ids, poses, **kw):
        return SimpleNamespace(poses=jumped[: len(obj_ids)], scores=np.ones(len(obj_ids)))

    monkeypatch.setattr(tracker.refiner, "refine_checked", refine_checked)
    state = tracker.update(f1.rgb(), f1.depth(), f1.K)
    assert state.lost[0] and state.evidence[0].moved > 1.0
    assert not state.lost[1:].any(), state.evidence
    np.testing.assert_allclose(state.poses[0], f0.instances[0].pose)  # the last good pose is kept


@pytest.mark.parametrize("hold", [HOLD_UNSEEN, None])
def test_an_untextured_solid_of_revolution_keeps_its_predicted_turn(monkeypatch, hold):
    """No image shows a plain cylinder turning about its axis: the tracker keeps the prediction
    there, and takes the rest of the refined motion; a textured one is taken as refined."""
    from types import SimpleNamespace

    import trimesh

    plain = trimesh.creation.cylinder(radius=0.04, height=0.1, sections=64)
    spotted = plain.copy()
    colours = np.random.default_rng(0).integers(0, 255, (len(plain.vertices), 4))
    spotted.visual = trimesh.visual.ColorVisuals(spotted, vertex_colors=colours)
    objects = cir.Objects.from_meshes({1: plain, 2: spotted})
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    poses = np.stack([np.eye(4), np.eye(4)])
    poses[:, :3, 3] = [[-0.06, 0.0, 0.6], [0.06, 0.0, 0.6]]
    rgb = np.zeros((240, 320, 3), np.uint8)
    tracker = cir.Tracker(objects=objects, refiner=cir.Refiner(model="dis", objects=objects), hold_unseen=hold)
    tracker.start(rgb, None, K, [1, 2], poses)
    turn = np.eye(4)
    turn[:3, :3] = trimesh.transformations.rotation_matrix(0.3, [0, 0, 1])[:3, :3]  # about the axis
    turn[:3, 3] = [0.004, -0.002, 0.0]  # and a shift the silhouette shows
    refined = poses @ turn
    monkeypatch.setattr(tracker.refiner, "refine_checked",
                        lambda image, obj_ids, p, **kw: SimpleNamespace(poses=refined, scores=np.ones(2)))
    state = tracker.update(rgb, None, K)
    assert not state.lost.any(), state.evidence
    np.testing.assert_allclose(state.poses[1], refined[1], atol=1e-9)  # textured: as refined
    kept = np.eye(4)
    kept[:3, 3] = turn[:3, 3]
    np.testing.assert_allclose(state.poses[0], poses[0] @ kept if hold else refined[0], atol=2e-3)


@pytest.mark.parametrize("how,reacquire_score,taken", [("track", None, True), ("full", None, False),
                                                         ("full", 0.2, True), ("track", 0.5, False)])
def test_a_re_acquired_estimate_must_score_reacquire_score(video, how, reacquire_score, taken):
    """An estimate from one (perhaps false) detection has no frames before it to vouch for it: it
    must also score ``reacquire_score``; by default 0.25 for the whole funnel's finished poses and
    nothing for the per-frame schedule's rough ones, which the next frames refine."""
    from types import SimpleNamespace

    from cir.track.tracker import REACQUIRE_SCORE

    ds, frames, objects = video
    f0 = frames[0]
    estimator = SimpleNamespace(estimate=lambda rgb, depth, K, dets: SimpleNamespace(
        poses=np.stack([f0.instances[0].pose]), scores=np.array([0.2])))
    tracker = cir.Tracker(objects=objects, refiner=cir.Refiner(model="dis", objects=objects), estimator=estimator,
                          reacquire_schedule=how, reacquire_score=reacquire_score)
    assert tracker.reacquire_score == (REACQUIRE_SCORE[how] if reacquire_score is None else reacquire_score)
    assert REACQUIRE_SCORE["track"] <= 0.2 < REACQUIRE_SCORE["full"]
    ids = [i.obj_id for i in f0.instances]
    state = tracker.start(f0.rgb(), f0.depth(), f0.K, ids, np.stack([i.pose for i in f0.instances]))
    assert not state.lost.any()
    state.lost[0] = True  # object 0 was lost; its true pose comes back from the estimator, scored 0.2
    found = tracker.reacquire([cir.Detection(obj_id=ids[0], box=(10, 10, 40, 40))])
    assert found == ([0] if taken else []) and state.lost[0] == (not taken)


def test_a_start_from_detections_refuses_estimates_as_re_acquisition_does(video):
    """A first frame's false detection must not start a track on something else: an estimate that
    scores below ``reacquire_score``, or is no pose at all, starts lost; ``cir track`` without
    initial poses starts this way."""
    from types import SimpleNamespace

    from cir.data.results import PoseEstimate
    from cir.track.dataset import track_dataset

    ds, frames, objects = video
    f0 = frames[0]
    a, b, c = f0.instances[:3]
    estimator = SimpleNamespace(estimate=lambda rgb, depth, K, dets: SimpleNamespace(
        poses=np.stack([a.pose, b.pose, np.full((4, 4), np.nan)])[:len(dets)],
        scores=np.array([0.9, 0.2, np.nan])[:len(dets)]))
    dets = [cir.Detection(obj_id=i.obj_id, box=(10, 10, 40, 40)) for i in (a, b, c)]

    def make():
        return cir.Tracker(objects=objects, refiner=cir.Refiner(model="dis", objects=objects), estimator=estimator,
                           reacquire_score=0.25)

    state = make().start_from_detections(f0.rgb(), f0.depth(), f0.K, dets)
    assert state.obj_ids == [a.obj_id, b.obj_id, c.obj_id]
    assert state.lost.tolist() == [False, True, True]
    np.testing.assert_allclose(state.scores, [0.9, 0.0, 0.0])
    assert state.evidence[1] is None and state.evidence[2] is None
    with pytest.raises(ValueError, match="no detections"):
        make().start_from_detections(f0.rgb(), f0.depth(), f0.K, [])
    with pytest.raises(ValueError, match=r"detections\[0\].obj_id = 99"):
        make().start_from_detections(f0.rgb(), f0.depth(), f0.K, [cir.Detection(obj_id=99, box=(1, 1, 5, 5))])

    run = track_dataset(ds, make, detections={(1, 0): dets[:2]}, progress=False, report=lambda m: None)
    first = [e.obj_id for e in run.estimates if e.im_id == 0]
    assert first == [a.obj_id]
    assert not any(e.obj_id == b.obj_id for e in run.estimates)  # no later detection finds it again
    assert isinstance(run.estimates[0], PoseEstimate)


def test_the_second_refiner_is_dis_beside_a_learned_model_and_named_when_bad(video):
    from cir.track.tracker import _is_dis

    ds, frames, objects = video
    dis = cir.Refiner(model="dis", objects=objects)
    learned = cir.Tracker(objects=objects, refiner=cir.Refiner(objects=objects))
    assert _is_dis(learned.second_refiner) and learned.second_refiner.config.num_views == 1
    assert cir.Tracker(objects=objects, refiner=dis).second_refiner is None
    assert cir.Tracker(objects=objects, refiner=cir.Refiner(objects=objects), second_refiner=None).second_refiner is None
    for bad in ("dis", 3):
        with pytest.raises(ValueError, match="second_refiner"):
            cir.Tracker(objects=objects, refiner=dis, second_refiner=bad)


def test_each_object_keeps_the_candidate_the_sensor_supports_more(video, monkeypatch):
    """With depth, each object is refined by both refiners and keeps the pose whose render the
    measured depth confirms on more of its visible surface; without depth only the first runs."""
    from types import SimpleNamespace

    from cir.eval.tracking import adds_error

    ds, frames, objects = video
    f0, f1, f2 = frames[:3]
    ids = [i.obj_id for i in f0.instances]
    tracker = cir.Tracker(objects=objects, refiner=cir.Refiner(model="dis", objects=objects),
                          second_refiner=cir.Refiner(model="dis", objects=objects), hold_unseen=None,
                          min_depth_agreement=0.0, min_depth_support=0.0)
    tracker.start(f0.rgb(), f0.depth(), f0.K, ids, np.stack([i.pose for i in f0.instances]))
    truth = np.stack([i.pose for i in f1.instances])
    off = truth.copy()
    off[:, :3, 3] += np.array([0.0, 0.0, 0.03])  # 3 cm behind the surface the sensor sees
    calls = []

    def answering(name, poses):
        def refine_checked(image, obj_ids, init, **kw):
            calls.append(name)
            return SimpleNamespace(poses=poses[: len(obj_ids)], scores=np.full(len(obj_ids), 0.5))
        return refine_checked

    first_says, second_says = truth.copy(), truth.copy()
    first_says[0], second_says[1:] = off[0], off[1:]
    monkeypatch.setattr(tracker.refiner, "refine_checked", answering("first", first_says))
    monkeypatch.setattr(tracker.second_refiner, "refine_checked", answering("second", second_says))
    state = tracker.update(f1.rgb(), f1.depth(), f1.K)
    assert calls == ["first", "second"]
    for k, inst in enumerate(f1.instances):
        if state.evidence[k].depth_support is None:
            continue
        err = adds_error(state.poses[k][:3, :3], state.poses[k][:3, 3], inst.pose[:3, :3], inst.pose[:3, 3],
                         objects[inst.obj_id].points)
        assert err < 1e-6, (k, err, state.evidence[k])  # the true pose won, whichever refiner gave it
    assert state.evidence[0].depth_support is not None

    calls.clear()
    tracker.update(f2.rgb(), None, f2.K)
    assert calls == ["first"]  # without depth there is nothing to pick by


def test_each_frame_is_refined_with_its_own_intrinsics(video, monkeypatch):
    """Intrinsics may change between frames (a zoom, another crop of the sensor): each update uses its own."""
    from types import SimpleNamespace

    ds, frames, objects = video
    f0, f1, f2 = frames[:3]
    tracker = cir.Tracker(objects=objects, refiner=cir.Refiner(model="dis", objects=objects))
    tracker.start(f0.rgb(), f0.depth(), f0.K, [i.obj_id for i in f0.instances], np.stack([i.pose for i in f0.instances]))
    seen = []

    def refine_checked(image, obj_ids, poses, **kw):
        seen.append(np.array(image.K))
        return SimpleNamespace(poses=np.asarray(poses), scores=np.ones(len(obj_ids)))

    monkeypatch.setattr(tracker.refiner, "refine_checked", refine_checked)
    zoomed = np.array(f2.K, np.float64)
    zoomed[:2, :2] *= 1.2
    tracker.update(f1.rgb(), f1.depth(), f1.K)
    tracker.update(f2.rgb(), f2.depth(), zoomed)
    np.testing.assert_allclose(seen[0], f1.K)
    np.testing.assert_allclose(seen[1], zoomed)
