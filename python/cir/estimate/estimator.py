"""``cir.Estimator``: 6D poses from detections, with no initial pose.

Per detection: a translation from the box (and the depth in the mask), an SO(3) grid reduced by
the object's symmetries, every hypothesis scored at once by low-resolution render-and-compare
(:mod:`cir.estimate.scoring`), the best ``refine_top`` (kept apart by at least twice the grid
spacing) refined by the CIR refiner, and the refined pose that agrees best with the observation
kept::

    import cir
    objects = cir.Objects.from_bop_models("models/")
    est = cir.Estimator(objects=objects, refiner=cir.Refiner(model="dis"))
    out = est.estimate(rgb, depth, K, [cir.Detection(obj_id=5, box=(x, y, w, h), mask=m)])
    out.poses, out.scores, out.hypotheses, out.timings

All detections of an image refine as one batch. Without depth (``depth=None``) the translation
comes from the box only and scoring uses the masks only.

With a ``coarse`` refiner the estimate is a funnel: the best ``refine_top`` hypotheses of each
detection are refined by it (DIS flow: a fraction of a network's cost), re-scored by their render
agreement, texture included (:mod:`cir.estimate.appearance`), and only the best ``fine_top`` go on
to ``refiner``, on a short schedule (``fine_schedule``), and only for detections whose coarse result
agrees less than ``accept_score``. With ``coarse_keep`` the coarse refiner runs its first outer loop on
every hypothesis and its other loops on the ``coarse_keep`` best by render agreement only. Every pick
(after the coarse refiner and the final one) weighs the texture agreement in, so that poses with the
same silhouette and depth but another face turned to the camera lose.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ..data.objects import stacked_points
from ..data.detections import as_detections
from .hypotheses import (DEFAULT_HYPOTHESES, grid_spacing, initial_translation, model_centre, reduce_by_symmetry,
                         rotation_angle, rotation_grid, symmetry_rotations)
from .scoring import HypothesisScorer

STAGES = ("hypotheses", "scoring", "coarse", "rescore", "refine", "final")

# a grid rotation is dropped when within this fraction of the grid spacing of a kept one composed
# with a symmetry: 0.75 keeps about N / |S| (600 -> 146 for 4-fold, 285 for 2-fold, 45 for a
# continuous axis) and still covers SO(3) modulo the symmetries within the spacing (measured)
SYMMETRY_TOLERANCE = 0.75

# The funnel's defaults (measured on seed 7 and the pybullet meshes, benchmarks/README.md "The fast
# path"): DIS refines the best FUNNEL_TOP hypotheses (REFINE_TOP without a funnel); the network then
# runs FUNNEL_SCHEDULE from DIS's pose, and only for detections whose DIS result agrees less than
# FUNNEL_ACCEPT. DIS's second loop refines only the FUNNEL_KEEP best after its first. The schedule
# and the threshold are RGB-D only: RGB keeps the refiner's schedule, whose 7 views it needs, and
# refines every detection, its agreement being the masks' alone.
REFINE_TOP = 4
FUNNEL_TOP = 3
FUNNEL_SCHEDULE = {"outer_loops": 1, "num_views": 3, "skip_mm": None}
FUNNEL_ACCEPT = 0.5
FUNNEL_KEEP = 1


def funnel_schedule(keep: Any = ()) -> dict:
    """:data:`FUNNEL_SCHEDULE` less the fields in ``keep`` (those a user set on the refiner stay theirs)."""
    return {k: v for k, v in FUNNEL_SCHEDULE.items() if k not in set(keep)}


@dataclass
class EstimateOutput:
    """What :meth:`Estimator.estimate` found for the M detections of one image (in their order)."""

    poses: np.ndarray  # (M, 4, 4) object-to-camera, metres
    scores: np.ndarray  # (M,) final score in [0, 1] (render agreement, and the refiner's confidence)
    hypotheses: np.ndarray  # (M,) index into the rotation grid of the hypothesis whose refinement won
    ranks: np.ndarray  # (M,) its rank among the scored hypotheses (0 = best before refinement)
    timings: dict[str, float]  # seconds: hypotheses, scoring, refine, final, total
    obj_ids: list[int] = field(default_factory=list)
    initial_poses: np.ndarray | None = None  # (M, K, 4, 4) the refined hypotheses' starting poses, by rank
    refined_poses: np.ndarray | None = None  # (M, K, 4, 4) each of them refined (a funnel: by the coarse
    # refiner, the finalists by both)
    refined_scores: np.ndarray | None = None  # (M, K) the finalists' final scores (nan elsewhere)
    hypothesis_scores: np.ndarray | None = None  # (M, K) their scores before refinement
    translation_source: list[str] = field(default_factory=list)  # "depth" or "box", per detection
    coarse_poses: np.ndarray | None = None  # (M, K, 4, 4) the hypotheses after the coarse refiner (a funnel)
    coarse_scores: np.ndarray | None = None  # (M, K) their render agreement, which picks the finalists and
    # ``accept_score`` compares (nan where not refined)


def _splits(refiner: Any) -> bool:
    """Whether a refiner's schedule has two or more outer loops in each mode (:meth:`cir.Refiner.split`)."""
    setup = getattr(refiner, "setup", None)
    return callable(getattr(refiner, "split", None)) and callable(setup) and \
        all(setup(rgb_only).config.outer_loops >= 2 for rgb_only in (False, True))


def coarse_refiner(objects: Any = None) -> Any:
    """The funnel's first refiner: DIS flow on a cheap schedule (measured in benchmarks/README.md)."""
    from ..refine.refiner import Refiner

    return Refiner(model="dis", preset="fast", objects=objects)


class Estimator:
    """Poses from detections (see the module docstring).

    Args:
        objects: :class:`cir.Objects` (or ``{obj_id: ObjectModel}``); default: the refiner's.
        refiner: a :class:`cir.Refiner` (default ``cir.Refiner(model="dis")``), used through
            its public ``refine``; None with ``refine_top=0`` scores hypotheses only.
        hypotheses: rotations in the SO(3) grid before symmetry reduction (default 600).
        refine_top: hypotheses refined per detection; None (default): :data:`FUNNEL_TOP` in a funnel,
            :data:`REFINE_TOP` otherwise; 0: keep the best unrefined.
        resolution: side of the scoring crop in cells (default 40).
        final_weight: weight of the refiner's confidence in the final score (the rest is the
            render-and-compare score of the refined pose).
        coarse: a :class:`cir.Refiner` that refines the ``refine_top`` hypotheses first; ``"auto"``
            (default): :func:`coarse_refiner` (DIS flow) in front of a learned ``refiner``, none in front
            of DIS; None: ``refiner`` refines them all.
        fine_top: with ``coarse``, how many of its results per detection ``refiner`` refines
            (default 1), the best by render agreement.
        appearance_weight: share of the texture agreement in every render-agreement score
            (the rest: mask and depth); 0 leaves texture out.
        coarse_keep: with ``coarse``, how many hypotheses per detection, the best by render agreement
            after the coarse refiner's first outer loop, go through its other loops; None: all; ``"auto"``
            (default): :data:`FUNNEL_KEEP` where the coarse refiner has two or more outer loops in each
            mode, all otherwise. An int needs such a coarse refiner.
        fine_start: where ``refiner`` starts in a funnel: ``"coarse"`` (the coarse refiner's pose) or
            ``"hypothesis"`` (the hypothesis the coarse refiner picked it by).
        accept_score: in an RGB-D funnel, a detection whose best coarse result agrees with the observation
            at least this well keeps it and skips ``refiner`` (default :data:`FUNNEL_ACCEPT`; None: every
            detection goes on). Without depth every detection goes on.
        fine_schedule: in a funnel, ``RefineConfig`` fields of the RGB-D schedule ``refiner`` runs after
            the coarse refiner, on a copy (:meth:`cir.Refiner.copy`; default :data:`FUNNEL_SCHEDULE`); None:
            ``refiner`` as given. The attribute holds the fields applied: None where there is no funnel or
            ``refiner`` has no ``copy``.
    """

    def __init__(self, objects: Any = None, refiner: Any = None, *, hypotheses: int = DEFAULT_HYPOTHESES,
                 refine_top: int | None = None, resolution: int = 40, n_points: int = 3000,
                 final_weight: float = 0.25, coarse: Any = "auto", fine_top: int = 1, appearance_weight: float = 0.3,
                 coarse_keep: int | str | None = "auto", fine_start: str = "coarse",
                 accept_score: float | None = FUNNEL_ACCEPT, fine_schedule: dict | None = FUNNEL_SCHEDULE):
        if refiner is None and refine_top:
            from ..refine.refiner import Refiner

            refiner = Refiner(model="dis", objects=objects)
        objects = objects if objects is not None else getattr(refiner, "objects", None)
        if objects is None:
            raise ValueError("Estimator: no objects; pass objects=cir.Objects.from_bop_models(...)")
        if refine_top is not None and (isinstance(refine_top, bool) or not isinstance(refine_top, int)
                                       or refine_top < 0):
            raise ValueError(f"Estimator: refine_top must be None or an int >= 0, got {refine_top!r}")
        for name, value in (("final_weight", final_weight), ("appearance_weight", appearance_weight)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
                raise ValueError(f"Estimator: {name} must be a number in [0, 1], got {value!r}")
        if isinstance(fine_top, bool) or not isinstance(fine_top, int) or fine_top < 1:
            raise ValueError(f"Estimator: fine_top must be an int >= 1, got {fine_top!r}")
        if accept_score is not None and (isinstance(accept_score, bool) or not isinstance(accept_score, (int, float))
                                         or not 0.0 <= accept_score <= 1.0):
            raise ValueError(f"Estimator: accept_score must be None or a number in [0, 1], got {accept_score!r}")
        auto_keep = isinstance(coarse_keep, str) and coarse_keep == "auto"
        if not auto_keep and coarse_keep is not None and (isinstance(coarse_keep, bool)
                                                          or not isinstance(coarse_keep, int) or coarse_keep < 1):
            raise ValueError(f"Estimator: coarse_keep must be 'auto', None or an int >= 1, got {coarse_keep!r}")
        if fine_start not in ("coarse", "hypothesis"):
            raise ValueError(f"Estimator: fine_start must be 'coarse' or 'hypothesis', got {fine_start!r}")
        if isinstance(coarse, str) and coarse == "auto":
            from ..refine.dis import DisEstimator

            learned = refiner is not None and not isinstance(getattr(refiner, "estimator", None), (DisEstimator, type(None)))
            coarse = coarse_refiner(objects) if learned and refine_top != 0 else None
        if coarse is not None and not callable(getattr(coarse, "refine", None)):
            raise TypeError(f"Estimator: coarse must be a cir.Refiner, 'auto' or None, got {coarse!r}")
        if fine_schedule is not None and not isinstance(fine_schedule, dict):
            raise TypeError(f"Estimator: fine_schedule must be a dict of RefineConfig fields or None, "
                            f"got {fine_schedule!r}")
        if refine_top is None:
            refine_top = FUNNEL_TOP if coarse is not None else REFINE_TOP
        applies = coarse is not None and refine_top and fine_schedule and callable(getattr(refiner, "copy", None))
        if applies:
            refiner = refiner.copy().configure("rgbd", **fine_schedule)  # names a bad field
        self.objects = objects
        self.refiner = refiner
        self.coarse = coarse if refine_top else None
        if auto_keep:  # the funnel's default where the coarse refiner can run it
            coarse_keep = FUNNEL_KEEP if self.coarse is not None and _splits(self.coarse) else None
        self.coarse_keep = coarse_keep if self.coarse is not None else None
        # (refiner, how many hypotheses per detection it refines: None all, else the best after the stage before)
        self._coarse_stages = [(self.coarse, None)]
        if self.coarse_keep is not None:
            if not callable(getattr(self.coarse, "split", None)):
                raise TypeError(f"Estimator: coarse_keep needs a coarse cir.Refiner (one with split), got {self.coarse!r}")
            if not _splits(self.coarse):
                raise ValueError("Estimator: coarse_keep needs a coarse refiner of at least 2 outer loops in each mode")
            head, tail = self.coarse.split(1)
            self._coarse_stages = [(head, None), (tail, self.coarse_keep)]
        self.refine_top = refine_top
        self.fine_top = min(fine_top, max(refine_top, 1)) if coarse is not None else max(refine_top, 1)
        self.final_weight = float(final_weight)
        self.appearance_weight = float(appearance_weight)
        self.fine_start = fine_start
        self.accept_score = accept_score
        self.fine_schedule = dict(fine_schedule) if applies else None  # what the refiner runs, not what was asked
        self.grid = rotation_grid(hypotheses)  # validates the count
        self.spacing = grid_spacing(hypotheses)
        self.scorer = HypothesisScorer(objects, resolution=resolution, n_points=n_points,
                                       appearance_weight=appearance_weight)
        self._reduced: dict[int, np.ndarray] = {}

    def grid_for(self, obj_id: int) -> np.ndarray:
        """Indices of the grid rotations kept for an object after symmetry reduction."""
        if obj_id not in self._reduced:
            obj = self.objects[obj_id]
            syms = symmetry_rotations(obj, self.spacing / 2)
            self._reduced[obj_id] = reduce_by_symmetry(self.grid, syms, SYMMETRY_TOLERANCE * self.spacing)
        return self._reduced[obj_id]

    def _pick_top(self, R: np.ndarray, scores: np.ndarray, k: int) -> list[int]:
        """Up to k indices, best score first, each at least 2 grid spacings from those before."""
        order = np.argsort(-scores, kind="stable")
        chosen: list[int] = []
        for i in order:
            if len(chosen) == k:
                break
            if chosen and rotation_angle(R[chosen], R[i][None]).min() < 2 * self.spacing:
                continue
            chosen.append(int(i))
        for i in order:  # fewer distinct ones than k: fill with the next best
            if len(chosen) == k:
                break
            if int(i) not in chosen:
                chosen.append(int(i))
        return chosen

    def estimate(self, rgb: Any, depth: Any, K: Any, detections: Any) -> EstimateOutput:
        """Poses for the detections of one image.

        Args:
            rgb: (H, W, 3) uint8 or float in [0, 1].
            depth: (H, W) metres (0 = missing), or None: RGB only (translation from the box).
            K: (3, 3) intrinsics.
            detections: a list of :class:`cir.Detection` (box x, y, w, h; optional visible mask)
                or a mapping of arrays (see :func:`cir.data.detections.as_detections`).

        Raises ``ValueError`` naming the bad argument or detection.
        """
        from ..refine.validate import check_image, pose_problem

        t_start = time.perf_counter()
        image = check_image(rgb, depth, K)  # once: every refinement stage below takes it as it is
        img, d, Kn, size = image.rgb, image.depth, image.K, image.size
        dets = as_detections(detections)
        timings = {s: 0.0 for s in STAGES}
        M = len(dets)
        k = max(self.refine_top, 1)
        if M == 0:
            timings["total"] = time.perf_counter() - t_start
            return EstimateOutput(np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64), timings)
        H, W = size
        for i, det in enumerate(dets):
            where = det.where or f"detections[{i}]"
            if det.obj_id not in self.objects:
                raise ValueError(f"{where}: unknown obj_id {det.obj_id}; the objects are {sorted(self.objects)}")
            det.get_mask(size)  # decodes; a mask of another size is an error naming the detection
            x, y, w, h = det.box
            if x + w < 0 or y + h < 0 or x > W - 1 or y > H - 1:
                raise ValueError(f"{where}: box {det.box.tolist()} (x, y, w, h) lies outside the {W}x{H} image")

        init = np.full((M, k, 4, 4), np.nan)
        hyp_scores = np.full((M, k), np.nan)
        hyp_index = np.full((M, k), -1, np.int64)
        sources, observations = [], []
        for i, det in enumerate(dets):
            t0 = time.perf_counter()
            obj = self.objects[det.obj_id]
            mask = det.get_mask(size)
            centre, how = initial_translation(det.box_xyxy, Kn, obj, d, mask)
            sources.append(how)
            idx = self.grid_for(det.obj_id)
            R = torch.from_numpy(self.grid[idx]).float()
            obs = self.scorer.observe(det.box_xyxy, Kn, mask, d, rgb=img)
            observations.append(obs)
            t1 = time.perf_counter()
            timings["hypotheses"] += t1 - t0
            rotated = self.scorer.rotate(det.obj_id, R)
            t = self.scorer.adjust(det.obj_id, rotated, obs, centre, Kn)
            s = self.scorer.score(det.obj_id, rotated, obs, t)["score"].numpy().astype(np.float64)
            s = np.where(np.isfinite(s), s, -1.0)
            top = self._pick_top(self.grid[idx], s, k)
            off = model_centre(obj)
            for j, h_i in enumerate(top):
                T = np.eye(4)
                T[:3, :3] = self.grid[idx[h_i]]
                T[:3, 3] = t[h_i].double().numpy() - T[:3, :3] @ off
                init[i, j] = T
                hyp_scores[i, j] = s[h_i]
                hyp_index[i, j] = idx[h_i]
            timings["scoring"] += time.perf_counter() - t1

        refined = init.copy()
        conf = np.full((M, k), np.nan)
        coarse_poses = coarse_scores = None
        candidates = [(i, j) for i in range(M) for j in range(k) if hyp_index[i, j] >= 0]
        if self.refine_top > 0:
            def fine(i: int, j: int, pose: np.ndarray) -> bool:  # a pose the refiner can start from
                return not pose_problem(pose, Kn, size, np.asarray(self.objects[dets[i].obj_id].points, np.float64))

            jobs = [(i, j) for i, j in candidates if fine(i, j, init[i, j])]
            if self.coarse is not None and jobs:
                for refiner, keep in self._coarse_stages:
                    t0 = time.perf_counter()
                    jobs_in = jobs if keep is None else \
                        [(i, j) for i in range(M) for j in self._best(agreement[i], keep)]  # the best go on
                    self._refine(refiner, image, dets, jobs_in, refined, None)
                    for i, j in jobs_in:  # a coarse pose that left the image falls back to its hypothesis
                        if not fine(i, j, refined[i, j]):
                            refined[i, j] = init[i, j]
                    timings["coarse"] += time.perf_counter() - t0
                    t0 = time.perf_counter()
                    scored = self._agreement(img, Kn, dets, observations, refined, jobs_in)
                    agreement = scored if keep is None else np.where(np.isnan(scored), agreement, scored)
                    timings["rescore"] += time.perf_counter() - t0
                coarse_poses = refined.copy()
                t0 = time.perf_counter()
                coarse_scores = agreement.copy()
                jobs = [(i, j) for i in range(M) for j in self._best(agreement[i], self.fine_top)]
                # the final pick is among the finalists (a detection without any keeps its candidates)
                candidates = jobs + [(i, j) for i, j in candidates if i not in {i2 for i2, _ in jobs}]
                if self.accept_score is not None and d is not None:  # good enough already: no fine refinement
                    # (RGB's mask-only agreement is no such evidence: 0.635 -> 0.535 at 0.5 on seed 7)
                    jobs = [(i, j) for i, j in jobs if not np.nanmax(agreement[i]) >= self.accept_score]
                if self.fine_start == "hypothesis":
                    for i, j in jobs:
                        refined[i, j] = init[i, j]
                timings["rescore"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            if jobs:
                self._refine(self.refiner, image, dets, jobs, refined, conf)
            timings["refine"] += time.perf_counter() - t0

        t0 = time.perf_counter()
        final = np.full((M, k), np.nan)
        agreement = self._agreement(img, Kn, dets, observations, refined, candidates)
        w = self.final_weight
        final[:] = np.where(np.isfinite(conf), (1 - w) * agreement + w * np.clip(conf, 0, 1), agreement)
        timings["final"] += time.perf_counter() - t0

        poses = np.zeros((M, 4, 4))
        scores = np.zeros(M)
        chosen = np.full(M, -1, np.int64)
        ranks = np.full(M, -1, np.int64)
        for i in range(M):
            f = np.where(np.isfinite(final[i]), final[i], -np.inf)
            j = int(np.argmax(f))
            if not np.isfinite(f[j]):
                raise ValueError(f"{dets[i].where or f'detections[{i}]'}: no hypothesis could be scored")
            poses[i] = refined[i, j]
            scores[i] = float(np.clip(final[i, j], 0.0, 1.0))
            chosen[i] = hyp_index[i, j]
            ranks[i] = j
        timings["total"] = time.perf_counter() - t_start
        return EstimateOutput(poses, scores, chosen, ranks, timings, [d_.obj_id for d_ in dets], init, refined,
                              final, hyp_scores, sources, coarse_poses, coarse_scores)

    @staticmethod
    def _best(scores: np.ndarray, n: int) -> list[int]:
        """Indices of the n best finite scores, best first."""
        order = [int(j) for j in np.argsort(-np.where(np.isfinite(scores), scores, -np.inf), kind="stable")]
        return [j for j in order if np.isfinite(scores[j])][:n]

    def _refine(self, refiner: Any, image: Any, dets: list, jobs: list[tuple[int, int]], poses: np.ndarray,
                conf: np.ndarray | None) -> None:
        """Refine poses[i, j] for the (i, j) in jobs in one batch, in place (and their confidences).
        The jobs' poses passed ``pose_problem`` and the image ``check_image``: a cir Refiner takes
        them unchecked (another refiner gets its ``refine`` arguments)."""
        ids, start = [dets[i].obj_id for i, _ in jobs], np.stack([poses[i, j] for i, j in jobs])
        if hasattr(refiner, "refine_checked"):
            out = refiner.refine_checked(image, ids, start, objects=self.objects, poses_checked=True)
        else:
            out = refiner.refine(image.rgb, image.depth, image.K, ids, start, objects=self.objects)
        for (i, j), pose, c in zip(jobs, out.poses, out.scores):
            if np.all(np.isfinite(pose)):
                poses[i, j] = pose
                if conf is not None:
                    conf[i, j] = float(c)

    def _agreement(self, img: np.ndarray, K: np.ndarray, dets: list, observations: list, poses: np.ndarray,
                   jobs: list[tuple[int, int]]) -> np.ndarray:
        """(M, k) render agreement of poses[i, j] for the (i, j) in jobs (nan elsewhere): the mask-and-depth
        score, with ``appearance_weight`` of texture agreement where a renderer is at hand."""
        out = np.full(poses.shape[:2], np.nan)
        jobs = [(i, j) for i, j in jobs if np.all(np.isfinite(poses[i, j]))]
        if not jobs:
            return out
        for i in sorted({i for i, _ in jobs}):
            js = [j for i2, j in jobs if i2 == i]
            obj_id = dets[i].obj_id
            off = model_centre(self.objects[obj_id])
            Rs = torch.from_numpy(poses[i, js, :3, :3]).float()
            ts = torch.from_numpy(poses[i, js, :3, 3] + poses[i, js, :3, :3] @ off).float()
            geo = self.scorer.score(obj_id, self.scorer.rotate(obj_id, Rs), observations[i], ts)["score"]
            out[i, js] = geo.numpy().astype(np.float64)
        renderer = self._renderer()
        if self.appearance_weight > 0 and renderer is not None:
            from .appearance import appearance

            ids = [dets[i].obj_id for i, _ in jobs]
            pts = torch.from_numpy(stacked_points(self.objects, ids))
            app = appearance(torch.from_numpy(img).permute(2, 0, 1).float(), torch.from_numpy(K),
                             torch.from_numpy(np.stack([poses[i, j] for i, j in jobs])), pts, ids, renderer)
            a = self.appearance_weight
            for (i, j), agree in zip(jobs, app.agreement.numpy().astype(np.float64)):
                out[i, j] = (1 - a) * out[i, j] + a * agree
        return out

    def _renderer(self) -> Any:
        for refiner in (self.refiner, self.coarse):
            if refiner is not None and hasattr(refiner, "renderer_for"):
                return refiner.renderer_for(self.objects)
        return None
