"""``cir.Tracker``: 6D poses through a video, from one registration, that notice when they are lost.

Each frame, every tracked object is refined from its previous pose (optionally moved on by its
last frame-to-frame motion, ``motion="constant_velocity"``) with a cheap schedule of the same
refiner: by default one outer loop with 3 views for a learned model (7 without depth) and with one
view for DIS flow (:func:`default_schedule`); a schedule, not another loop. With depth, a learned
model's tracker also refines each object with DIS flow (``second_refiner``) and keeps the pose the
measured depth supports more. Then each object is judged on evidence a user can check
(:mod:`cir.track.evidence`):

* it is **lost** when less than ``min_in_view`` of its rendered silhouette falls inside the
  image; when (with depth) less than ``min_depth_agreement`` of its rendered pixels with a
  measured depth agree with it rather than lie in front of a surface seen behind them, or less
  than ``min_depth_support`` of them are confirmed by the sensor at all (a pose pushed behind the
  scene contradicts nothing); when the frame's refinement moved it more than ``max_step`` of its
  diameters (farther than a refiner sees from its crop: it slid onto something else, typically
  after the object itself jumped out of the crop); or when the refiner's confidence drops below
  ``min_score``;
* a lost object is not reported (``TrackState.lost``) and not refined until it is found again:
  :meth:`Tracker.reacquire` (or the ``detections`` of :meth:`Tracker.update`) runs the estimator
  on the frame's detections of the lost objects alone, and an object whose estimate passes the
  same checks and scores at least ``reacquire_score`` (the estimator's score: a false detection's
  estimate can pass the checks a running track must keep passing) is tracked again.

A symmetric object (its models' listed symmetries) is reported in whichever of its equivalent
poses is nearest the last one, so its track does not jump between them. An object of one colour
keeps its predicted pose along the motions its shape does not show (a solid of revolution turning
about its axis: :mod:`cir.geometry.observability`), where no image can correct a refiner's drift.

Example::

    tracker = cir.Tracker(objects=objects)                  # the shipped model; refiner=cir.Refiner(model="dis")
    state = tracker.start(rgb0, depth0, K, obj_ids, poses0)  # or start_from_detections(rgb0, depth0, K, dets0)
    for rgb, depth in frames:
        state = tracker.update(rgb, depth, K)                # or update(..., detections=dets) to re-acquire
        state.poses[~state.lost], state.scores
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from ..geometry import observability
from ..geometry.symmetry import nearest_symmetric
from ..refine.validate import check_image, pose_problem
from .evidence import Evidence, evidence

MOTIONS = (None, "constant_velocity")
REACQUIRE_SCHEDULES = ("auto", "track", "full")
# RefineConfig fields of the per-frame refinement (benchmarks/README.md). DIS with one view: about
# twice the object-frames per second of three, for 1.5 points of AUC ADD. The network with depth, DIS
# beside it: 3 views as accurate as 7 at half the time. Without depth, and so without DIS beside it,
# 7 views (3 found one of the two returning objects again, 7 both)
TRACK_SCHEDULE = {"outer_loops": 1, "num_views": 3}
RGB_TRACK_SCHEDULE = {"outer_loops": 1, "num_views": 7}
DIS_TRACK_SCHEDULE = {"outer_loops": 1, "num_views": 1}
# Below this colour spread (0-255) an object shows its motion by its shape alone
UNIFORM_SPREAD = 2.0
# Default Tracker(reacquire_score=) per re-acquisition schedule. On the bench sequences estimates
# from false detections scored 0.22-0.24; so did rough "track" ones the next frames would refine,
# which therefore need none (docs/tracking.md)
REACQUIRE_SCORE = {"track": 0.0, "full": 0.25}
# Default Tracker(hold_unseen=): the information below which an untextured object's motion is unseen
HOLD_UNSEEN = 0.04


def parse_hold_unseen(text: str) -> float | None:
    """A ``hold_unseen`` value written as text: a number in (0, 1], or ``none`` (off)."""
    if str(text).lower() == "none":
        return None
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0 < value <= 1:
        raise ValueError(f"expected a number in (0, 1] or 'none', got {text!r}")
    return value


def _is_dis(refiner: Any) -> bool:
    """Whether a refiner runs DIS flow (the defaults differ from a learned model's)."""
    from ..refine.dis import DisEstimator

    return isinstance(getattr(refiner, "estimator", None), DisEstimator)


def _supported_better(ev: Evidence, than: Evidence) -> bool:
    """Whether the sensor's depth confirms more of a candidate's visible surface than of another's
    (without a verdict on either, the first candidate stays)."""
    a, b = ev.depth_support, than.depth_support
    return a is not None and b is not None and a > b


def default_schedule(refiner: Any, mode: str = "rgbd") -> dict:
    """The per-frame schedule fields a tracker uses for this refiner by default, in ``mode``
    (``"rgbd"`` or ``"rgb"``)."""
    if mode not in ("rgbd", "rgb"):
        raise ValueError(f"default_schedule: mode must be 'rgbd' or 'rgb', got {mode!r}")
    if _is_dis(refiner):
        return dict(DIS_TRACK_SCHEDULE)
    return dict(TRACK_SCHEDULE if mode == "rgbd" else RGB_TRACK_SCHEDULE)


@dataclass
class TrackState:
    """The tracks after a frame."""

    frame: int  # frames seen, the first being 0
    obj_ids: list[int]
    poses: np.ndarray  # (M, 4, 4) object-to-camera poses; a lost object's is its last good one
    scores: np.ndarray  # (M,) the refiner's confidence in [0, 1] (0 while lost)
    lost: np.ndarray  # (M,) bool
    evidence: list[Evidence | None] = field(default_factory=list)  # per object, this frame's (None: lost, not judged)
    reacquired: list[int] = field(default_factory=list)  # indices found again in this frame
    timings: dict[str, float] = field(default_factory=dict)  # seconds: refine, judge, reacquire, total

    @property
    def tracked(self) -> np.ndarray:
        """Indices of the objects reported in this frame."""
        return np.flatnonzero(~self.lost)


class Tracker:
    """Tracks M known objects through the frames of one camera (see the module docstring).

    Args:
        objects: the models (``cir.Objects``); default: the refiner's.
        refiner: a ``cir.Refiner``; default: the shipped model. It is left as it is: the tracker
            refines with a copy (:meth:`cir.Refiner.copy`) whose schedule ``schedule`` changes.
        schedule: ``RefineConfig`` fields changed from the per-frame defaults
            (:func:`default_schedule`: for a learned model one outer loop with 3 views with depth,
            :data:`TRACK_SCHEDULE`, and 7 without, :data:`RGB_TRACK_SCHEDULE`; for DIS flow one
            outer loop with one view, :data:`DIS_TRACK_SCHEDULE`), in both modes.
        second_refiner: a second ``cir.Refiner`` that also refines each object of an RGB-D frame
            (on its :func:`default_schedule`); each object keeps the pose whose render the measured
            depth supports more. ``"auto"`` (default): DIS flow beside a learned model, none beside
            DIS; None: off.
        estimator: a ``cir.Estimator`` for :meth:`reacquire`; default one made on first use, whose
            refiner is chosen by ``reacquire_schedule``.
        reacquire_schedule: the default estimator's refinement: ``"track"``, the per-frame schedule (a
            rough pose suffices: the next frames refine it on); ``"full"``, ``refiner`` as it is (its own
            schedule) through the estimator's whole funnel (4 hypotheses, each through all of DIS's
            loops, none accepted from DIS alone); ``"auto"`` (default): ``"track"`` for DIS flow,
            ``"full"`` for a learned model (on the bench sequences DIS lost nothing at half the time;
            the learned model lost 10 points of AUC ADD, benchmarks/README.md).
        motion: None or ``"constant_velocity"`` (each object's last frame-to-frame motion applied
            again before refining).
        hold_unseen: for an object of one colour, the information (an eigenvalue of
            :func:`cir.geometry.observability.shape_information`, in [0, 1]) below which a motion
            counts as unseen and keeps the prediction; None: every refined pose is taken as it is.
        min_in_view, min_depth_agreement, min_depth_support, max_step, min_score: the lost
            criteria (module docstring).
        reacquire_score: the estimator's score (``EstimateOutput.scores``) a re-acquired pose needs
            besides passing those criteria: a track vouches for its pose by the frames before, an
            estimate from one (perhaps false) detection does not. None (default): by the
            re-acquisition schedule (:data:`REACQUIRE_SCORE`): 0.25 for ``"full"``, whose poses are
            finished, and 0 for ``"track"``, whose rough poses the next frames refine.
    """

    def __init__(self, objects: Any = None, refiner: Any = None, *, schedule: dict | None = None,
                 estimator: Any = None, reacquire_schedule: str = "auto", motion: str | None = None,
                 hold_unseen: float | None = HOLD_UNSEEN, min_in_view: float = 0.2,
                 min_depth_agreement: float = 0.5, min_depth_support: float = 0.05, max_step: float = 1.0,
                 min_score: float = 0.0, reacquire_score: float | None = None, second_refiner: Any = "auto"):
        from ..refine.refiner import Refiner

        if motion not in MOTIONS:
            raise ValueError(f"Tracker: motion must be one of {MOTIONS}, got {motion!r}")
        if reacquire_schedule not in REACQUIRE_SCHEDULES:
            raise ValueError(f"Tracker: reacquire_schedule must be one of {REACQUIRE_SCHEDULES}, "
                             f"got {reacquire_schedule!r}")
        for name, value in (("min_in_view", min_in_view), ("min_depth_agreement", min_depth_agreement),
                            ("min_depth_support", min_depth_support), ("min_score", min_score),
                            *([("reacquire_score", reacquire_score)] if reacquire_score is not None else [])):
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and 0 <= value <= 1):
                raise ValueError(f"Tracker: {name} must be a number in [0, 1], got {value!r}")
        if hold_unseen is not None and not (isinstance(hold_unseen, (int, float)) and not isinstance(hold_unseen, bool)
                                            and 0 < hold_unseen <= 1):
            raise ValueError(f"Tracker: hold_unseen must be None or a number in (0, 1], got {hold_unseen!r}")
        if not (isinstance(max_step, (int, float)) and not isinstance(max_step, bool) and max_step > 0):
            raise ValueError(f"Tracker: max_step must be a positive number of diameters, got {max_step!r}")
        self.base = refiner if refiner is not None else Refiner(objects=objects)
        self.objects = objects if objects is not None else self.base.objects
        if self.objects is None:
            raise ValueError("Tracker: no objects; pass objects=cir.Objects.from_bop_models(...)")
        self.refiner = self.base.copy()
        for mode in ("rgbd", "rgb"):  # the defaults of each mode, with the fields given changed
            self.refiner.configure(mode=mode, **(default_schedule(self.base, mode) | dict(schedule or {})))
        if isinstance(second_refiner, str) and second_refiner == "auto":
            second_refiner = None if _is_dis(self.base) else Refiner(model="dis", objects=self.objects)
        elif second_refiner is not None and not hasattr(second_refiner, "refine_checked"):
            raise ValueError(f"Tracker: second_refiner must be 'auto', None or a cir.Refiner, got {second_refiner!r}")
        self.second_refiner = (None if second_refiner is None
                               else second_refiner.copy().configure(mode="rgbd", **default_schedule(second_refiner)))
        self._estimator = estimator
        self.reacquire_schedule = reacquire_schedule
        self.motion = motion
        self.hold_unseen = hold_unseen
        self._shapes: dict[int, observability.ShapeInformation | None] = {}  # per obj_id; None: textured, never held
        self.min_in_view, self.min_depth_agreement, self.min_score = min_in_view, min_depth_agreement, min_score
        self.min_depth_support, self.max_step = min_depth_support, float(max_step)
        self._reacquire_score = reacquire_score
        self.state: TrackState | None = None
        self._previous: np.ndarray | None = None  # (M, 4, 4) poses one frame before, for the motion prior
        self._image = None  # the last frame, for reacquire

    # -- the tracks ---------------------------------------------------------
    def start(self, rgb: Any, depth: Any, K: Any, obj_ids: Sequence[int], poses: Any) -> TrackState:
        """Start tracking ``obj_ids`` from their poses (M, 4, 4) in this frame (frame 0); they are judged
        as every later frame is, so an object whose pose the image does not bear out starts lost."""
        image = check_image(rgb, depth, K)
        obj_ids = [int(o) for o in obj_ids]
        poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
        if len(poses) != len(obj_ids):
            raise ValueError(f"Tracker.start: {len(obj_ids)} obj_ids but {len(poses)} poses")
        for i, (o, pose) in enumerate(zip(obj_ids, poses)):
            if o not in self.objects:
                raise ValueError(f"Tracker.start: obj_ids[{i}] = {o} is not among the objects {sorted(self.objects)}")
            problem = self._pose_problem(image, o, pose)
            if problem:
                raise ValueError(f"Tracker.start: poses[{i}] (obj_id {o}): {problem}")
        return self._begin(image, obj_ids, poses, np.ones(len(obj_ids)), np.zeros(len(obj_ids), bool))

    def _begin(self, image: Any, obj_ids: list[int], poses: np.ndarray, scores: np.ndarray,
               refused: np.ndarray) -> TrackState:
        """Frame 0: each pose judged (the ``refused`` ones start lost unjudged)."""
        start = time.perf_counter()
        ev = [None if r else self._judge(image, o, p) for o, p, r in zip(obj_ids, poses, refused)]
        lost = np.array([e is None or not self._good(e, 1.0) for e in ev], bool)
        self.state = TrackState(0, obj_ids, poses.copy(), np.where(lost, 0.0, scores), lost, ev,
                                timings={"judge": time.perf_counter() - start})
        self._previous = None
        self._image = image
        return self.state

    def start_from_detections(self, rgb: Any, depth: Any, K: Any, detections: Any) -> TrackState:
        """Start tracking from the estimator on this frame's detections (``cir.Detection`` list), one
        track per detection. An estimate is taken as a re-acquired one would be: one that fails the
        lost checks, or scores below ``reacquire_score``, starts lost (a false detection would
        otherwise start a track on something else) and can be found again from later detections."""
        from ..data.detections import as_detections

        image = check_image(rgb, depth, K)
        dets = as_detections(detections)
        if not dets:
            raise ValueError("Tracker.start_from_detections: no detections to start from")
        for i, d in enumerate(dets):
            if d.obj_id not in self.objects:
                raise ValueError(f"Tracker.start_from_detections: detections[{i}].obj_id = {d.obj_id} is not among "
                                 f"the objects {sorted(self.objects)}")
        out = self.estimator.estimate(image.rgb, image.depth, image.K, dets)
        poses = np.asarray(out.poses, np.float64).reshape(-1, 4, 4)
        scores = np.asarray(out.scores, np.float64)
        refused = np.array([self._refused(score) or bool(self._pose_problem(image, d.obj_id, p))
                            for d, p, score in zip(dets, poses, scores)], bool)
        return self._begin(image, [d.obj_id for d in dets], poses, scores, refused)

    def update(self, rgb: Any, depth: Any, K: Any, detections: Any = None) -> TrackState:
        """Track into the next frame; with ``detections`` (``cir.Detection`` list) the lost objects
        that have one are re-acquired in this frame."""
        if self.state is None:
            raise RuntimeError("Tracker.update before Tracker.start")
        t0 = time.perf_counter()
        image = check_image(rgb, depth, K)
        s = self.state
        poses, scores, lost = s.poses.copy(), np.zeros(len(s.obj_ids)), s.lost.copy()
        evidence_now: list[Evidence | None] = [None] * len(s.obj_ids)
        live = [i for i in range(len(s.obj_ids)) if not lost[i]]
        start = self._predict(live)
        ok = [i for i in live if not self._pose_problem(image, s.obj_ids[i], start[i])]
        for i in set(live) - set(ok):  # the prediction left the image: lost
            lost[i] = True
        timings: dict[str, float] = {}
        outs = []
        if ok:
            ids, starts = [s.obj_ids[i] for i in ok], np.stack([start[i] for i in ok])
            refiners = [self.refiner] + ([self.second_refiner] if self.second_refiner is not None
                                         and image.depth is not None else [])
            outs = [r.refine_checked(image, ids, starts, objects=self.objects, check_depth=False, poses_checked=True)
                    for r in refiners]
        t1 = time.perf_counter()
        timings["refine"] = t1 - t0
        for k, i in enumerate(ok):
            o = s.obj_ids[i]
            best = None  # (pose, score, evidence) of the candidate kept
            for out in outs:
                pose = out.poses[k]
                if not np.all(np.isfinite(pose)):
                    continue
                pose = self._continued(o, self._held(o, pose, start[i]), s.poses[i])
                ev = self._judge(image, o, pose, moved_from=start[i])
                if best is None or _supported_better(ev, best[2]):
                    best = (pose, float(out.scores[k]), ev)
            if best is None:
                lost[i] = True
                continue
            poses[i], scores[i], evidence_now[i] = best
            if not self._good(evidence_now[i], scores[i]):
                lost[i] = True
                poses[i] = s.poses[i]  # keep the last good pose
        timings["judge"] = time.perf_counter() - t1
        self._previous = np.where(s.lost[:, None, None], poses, s.poses)  # the motion prior's last poses
        self.state = TrackState(s.frame + 1, s.obj_ids, poses, np.where(lost, 0.0, scores), lost, evidence_now,
                                timings=timings)
        self._image = image
        if detections is not None and lost.any():
            self.reacquire(detections)
        self.state.timings["total"] = time.perf_counter() - t0
        return self.state

    def reacquire(self, detections: Any) -> list[int]:
        """Estimate the lost objects that have a detection in the last frame; returns the indices found
        again (those whose estimate passes the lost checks are tracked from it)."""
        from ..data.detections import as_detections

        if self.state is None or self._image is None:
            raise RuntimeError("Tracker.reacquire before Tracker.start")
        s = self.state
        t0 = time.perf_counter()
        lost_ids = {s.obj_ids[i] for i in np.flatnonzero(s.lost)}
        dets = [d for d in as_detections(detections) if d.obj_id in lost_ids]
        found: list[int] = []
        if dets:
            image = self._image
            out = self.estimator.estimate(image.rgb, image.depth, image.K, dets)
            taken = set()
            for det, pose, score in sorted(zip(dets, out.poses, out.scores), key=lambda x: -x[2]):
                i = next((j for j in np.flatnonzero(s.lost) if s.obj_ids[j] == det.obj_id and j not in taken), None)
                if i is None:
                    continue
                if self._refused(score):  # before its render is judged
                    continue
                pose = self._continued(det.obj_id, pose, s.poses[i])
                ev = self._judge(image, det.obj_id, pose)
                if self._good(ev, float(score)):
                    taken.add(i)
                    s.poses[i], s.scores[i], s.lost[i] = pose, float(score), False
                    s.evidence[i] = ev
                    if self._previous is not None:
                        self._previous[i] = pose  # no motion carried over a loss
                    found.append(int(i))
        s.reacquired = found
        s.timings["reacquire"] = time.perf_counter() - t0
        return found

    # -- parts --------------------------------------------------------------
    @property
    def estimator(self) -> Any:
        if self._estimator is None:
            from ..estimate.estimator import REFINE_TOP, Estimator

            if self.reacquire_how == "track":  # the per-frame schedule as it is, also after a funnel's DIS
                self._estimator = Estimator(objects=self.objects, refiner=self.refiner, fine_schedule=None)
            else:  # the whole funnel: a re-acquired pose is what the next frames start from (the
                # estimator's cheaper default cost the learned tracker 10 points of AUC ADD)
                self._estimator = Estimator(objects=self.objects, refiner=self.base, refine_top=REFINE_TOP,
                                            coarse_keep=None, accept_score=None, fine_schedule=None)
        return self._estimator

    @property
    def reacquire_how(self) -> str:
        """The re-acquisition schedule in effect: ``"track"`` or ``"full"`` (``"auto"`` resolved)."""
        if self.reacquire_schedule != "auto":
            return self.reacquire_schedule
        return "track" if _is_dis(self.base) else "full"

    @property
    def reacquire_score(self) -> float:
        """The score a re-acquired estimate needs (as given, or the schedule's default)."""
        if self._reacquire_score is not None:
            return float(self._reacquire_score)
        return REACQUIRE_SCORE[self.reacquire_how]

    def _predict(self, live: list[int]) -> np.ndarray:
        """Start poses of this frame: the last ones, moved on by their last motion with the prior."""
        s = self.state
        start = s.poses.copy()
        if self.motion == "constant_velocity" and self._previous is not None:
            for i in live:
                step = s.poses[i] @ np.linalg.inv(self._previous[i])  # camera-frame motion, applied on the left
                start[i] = step @ s.poses[i]
        return start

    def _held(self, obj_id: int, pose: np.ndarray, predicted: np.ndarray) -> np.ndarray:
        """``pose`` kept at ``predicted`` along the motions an untextured object's shape does not show."""
        if self.hold_unseen is None:
            return pose
        if obj_id not in self._shapes:
            mesh = self.objects[obj_id].mesh
            uniform = observability.appearance_spread(mesh) < UNIFORM_SPREAD
            self._shapes[obj_id] = observability.shape_information(mesh) if uniform else None
        info = self._shapes[obj_id]
        return pose if info is None else observability.hold_unseen(pose, predicted, info, self.hold_unseen)

    def _continued(self, obj_id: int, pose: np.ndarray, last: np.ndarray) -> np.ndarray:
        """Of the poses a symmetric object looks the same in, the one nearest its last pose (as it
        is without one: a track that started lost from an estimate that was no pose)."""
        if not np.all(np.isfinite(last)):
            return pose
        return nearest_symmetric(pose, last, self.objects[obj_id].symmetries)

    def _judge(self, image: Any, obj_id: int, pose: np.ndarray, moved_from: np.ndarray | None = None) -> Evidence:
        renderer = self.refiner.renderer_for(self.objects)
        obj = self.objects[obj_id]
        ev = evidence(renderer, obj_id, obj, pose, image.K, image.size, image.depth)
        if moved_from is not None:
            ev.moved = float(np.linalg.norm(pose[:3, 3] - moved_from[:3, 3]) / obj.diameter)
        return ev

    def _pose_problem(self, image: Any, obj_id: int, pose: np.ndarray) -> str | None:
        return pose_problem(pose, image.K, image.size, np.asarray(self.objects[obj_id].points, np.float64))

    def _refused(self, score: float) -> bool:
        """Whether an estimate scores too little to start or resume a track (nan included)."""
        return not score >= self.reacquire_score

    def _good(self, ev: Evidence, score: float) -> bool:
        if ev.in_view < self.min_in_view or ev.moved > self.max_step:
            return False
        if ev.depth_agreement is not None and ev.depth_agreement < self.min_depth_agreement:
            return False
        if ev.depth_support is not None and ev.depth_support < self.min_depth_support:
            return False
        return score >= self.min_score
