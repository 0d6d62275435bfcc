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
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from .detections import as_detections
from .hypotheses import (DEFAULT_HYPOTHESES, grid_spacing, initial_translation, model_centre, reduce_by_symmetry,
                         rotation_angle, rotation_grid, symmetry_rotations)
from .scoring import HypothesisScorer

STAGES = ("hypotheses", "scoring", "refine", "final")

# a grid rotation is dropped when within this fraction of the grid spacing of a kept one composed
# with a symmetry: 0.75 keeps about N / |S| (600 -> 146 for 4-fold, 285 for 2-fold, 45 for a
# continuous axis) and still covers SO(3) modulo the symmetries within the spacing (measured)
SYMMETRY_TOLERANCE = 0.75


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
    refined_poses: np.ndarray | None = None  # (M, K, 4, 4) each of them refined
    refined_scores: np.ndarray | None = None  # (M, K) their final scores (nan where none)
    hypothesis_scores: np.ndarray | None = None  # (M, K) their scores before refinement
    translation_source: list[str] = field(default_factory=list)  # "depth" or "box", per detection


class Estimator:
    """Poses from detections (see the module docstring).

    Args:
        objects: :class:`cir.Objects` (or ``{obj_id: ObjectModel}``); default: the refiner's.
        refiner: a :class:`cir.Refiner` (default ``cir.Refiner(model="dis")``), used through
            its public ``refine``; None with ``refine_top=0`` scores hypotheses only.
        hypotheses: rotations in the SO(3) grid before symmetry reduction (default 600).
        refine_top: hypotheses refined per detection (default 4); 0: keep the best unrefined.
        resolution: side of the scoring crop in cells (default 40).
        final_weight: weight of the refiner's confidence in the final score (the rest is the
            render-and-compare score of the refined pose).
    """

    def __init__(self, objects: Any = None, refiner: Any = None, *, hypotheses: int = DEFAULT_HYPOTHESES,
                 refine_top: int = 4, resolution: int = 40, n_points: int = 3000, final_weight: float = 0.25):
        if refiner is None and refine_top:
            from ..refine.refiner import Refiner

            refiner = Refiner(model="dis", objects=objects)
        objects = objects if objects is not None else getattr(refiner, "objects", None)
        if objects is None:
            raise ValueError("Estimator: no objects; pass objects=cir.Objects.from_bop_models(...)")
        if isinstance(refine_top, bool) or not isinstance(refine_top, int) or refine_top < 0:
            raise ValueError(f"Estimator: refine_top must be an int >= 0, got {refine_top!r}")
        if not 0.0 <= final_weight <= 1.0:
            raise ValueError(f"Estimator: final_weight must be in [0, 1], got {final_weight!r}")
        self.objects = objects
        self.refiner = refiner
        self.refine_top = refine_top
        self.final_weight = float(final_weight)
        self.grid = rotation_grid(hypotheses)  # validates the count
        self.spacing = grid_spacing(hypotheses)
        self.scorer = HypothesisScorer(objects, resolution=resolution, n_points=n_points)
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
                or a mapping of arrays (see :func:`cir.estimate.detections.as_detections`).

        Raises ``ValueError`` naming the bad argument or detection.
        """
        from ..refine.validate import check_depth, check_K, check_rgb, pose_problem

        t_start = time.perf_counter()
        img = check_rgb(rgb)
        size = img.shape[:2]
        Kn = check_K(K, size)
        d = None if depth is None else check_depth(depth, size)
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
        sources = []
        for i, det in enumerate(dets):
            t0 = time.perf_counter()
            obj = self.objects[det.obj_id]
            mask = det.get_mask(size)
            centre, how = initial_translation(det.box_xyxy, Kn, obj, d, mask)
            sources.append(how)
            idx = self.grid_for(det.obj_id)
            R = torch.from_numpy(self.grid[idx]).float()
            obs = self.scorer.observe(det.box_xyxy, Kn, mask, d)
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
        if self.refine_top > 0:
            t0 = time.perf_counter()
            jobs = []
            for i, det in enumerate(dets):
                pts = np.asarray(self.objects[det.obj_id].points, np.float64)
                for j in range(k):
                    if hyp_index[i, j] >= 0 and not pose_problem(init[i, j], Kn, size, pts):
                        jobs.append((i, j))
            if jobs:
                out = self.refiner.refine(img, d, Kn, [dets[i].obj_id for i, _ in jobs],
                                          np.stack([init[i, j] for i, j in jobs]), objects=self.objects)
                for (i, j), pose, c in zip(jobs, out.poses, out.scores):
                    if np.all(np.isfinite(pose)):
                        refined[i, j] = pose
                        conf[i, j] = float(c)
            timings["refine"] += time.perf_counter() - t0

        t0 = time.perf_counter()
        final = np.full((M, k), np.nan)
        for i, det in enumerate(dets):
            ok = [j for j in range(k) if hyp_index[i, j] >= 0 and np.all(np.isfinite(refined[i, j]))]
            if not ok:
                continue
            obj = self.objects[det.obj_id]
            off = model_centre(obj)
            Rs = torch.from_numpy(refined[i, ok, :3, :3]).float()
            ts = torch.from_numpy(refined[i, ok, :3, 3] + refined[i, ok, :3, :3] @ off).float()
            obs = self.scorer.observe(det.box_xyxy, Kn, det.get_mask(size), d)
            s = self.scorer.score(det.obj_id, self.scorer.rotate(det.obj_id, Rs), obs, ts)["score"].numpy().astype(np.float64)
            c = conf[i, ok]
            w = self.final_weight
            final[i, ok] = np.where(np.isfinite(c), (1 - w) * s + w * np.clip(c, 0, 1), s)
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
                              final, hyp_scores, sources)
