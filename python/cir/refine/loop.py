"""The coupled iterative refinement loop for the B objects of one image.

    for each outer loop:
        make_pairs: crop around each object at its current pose, render N views about it,
                    subsample everything onto the 1/4 grid
        begin:      the estimator's per-outer state (features, pyramids, hidden state)
        for each inner loop:
            inner_step: induced correspondences, revision, BD-PnP (RGB: re-render the crop depth)

The step itself lives in :mod:`cir.refine.step`, shared with training. The crop
camera differs from the image camera only by its intrinsics, so the
object-to-crop-camera pose is the object-to-camera pose itself.
"""
from __future__ import annotations

import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Callable, Hashable, Sequence

import torch

from ..correspondence import CorrespondenceEstimator, Revision
from ..data.objects import mesh_diameter
from .presets import RefineConfig
from .step import begin, conventions_for, inner_step, make_pairs, solver_settings

STAGES = ("crop", "render", "flow", "solve")


@dataclass
class LoopResult:
    poses: torch.Tensor  # (B, 4, 4) float64, refined
    scores: torch.Tensor  # (B,) mean confidence of the last revision on the object, in [0, 1]
    timings: dict[str, float]  # seconds per stage (crop, render, flow, solve) and total, for the batch
    history: list[torch.Tensor] = field(default_factory=list)  # poses after each outer loop
    extras: dict[str, Any] | None = None  # the last revision's extras (e.g. confidence maps)
    boxes: torch.Tensor | None = None  # (B, 4) last crop boxes
    # the last inner iteration's confidence maps, when the estimator gives them (learned models):
    # {"r2i", "i2r"}: (B, N, H4, W4) on CPU; i2r lies on the last crop's grid, r2i on each render's
    confidence: dict[str, torch.Tensor] | None = None
    crop_size: tuple[int, int] | None = None  # (width, height) the crops were taken at
    stalled: torch.Tensor | None = None  # (B,) bool: BD-PnP found its system singular or empty at some step
    iterations: torch.Tensor | None = None  # (B,) int: inner iterations each object ran (fewer with stop_mm)


class _Clock:
    def __init__(self):
        self.t = {k: 0.0 for k in STAGES}

    @contextmanager
    def __call__(self, stage: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.t[stage] += time.perf_counter() - start


def _score(w_r2i: torch.Tensor, render_mask: torch.Tensor) -> torch.Tensor:
    # confidence = mean (u) weight on the object in the view at the final crop's pose
    w = w_r2i[:, 0, ..., 0]
    m = render_mask[:, 0].to(w.dtype)
    return ((w * m).sum((1, 2)) / m.sum((1, 2)).clamp(min=1)).clamp(0, 1)


def refine_objects(
    rgb: torch.Tensor,
    depth: torch.Tensor | None,
    K: torch.Tensor,
    obj_ids: Sequence[Hashable],
    points: torch.Tensor,
    poses: torch.Tensor,
    renderer: Any,
    estimator: CorrespondenceEstimator,
    config: RefineConfig,
    masks: torch.Tensor | None = None,
    coarse_estimator: CorrespondenceEstimator | None = None,
) -> LoopResult:
    """Refine the poses of the B objects of one image together.

    Args:
        rgb: (3, H, W) float image in [0, 1].
        depth: (H, W) metres (0 = missing), or None for RGB mode.
        K: (3, 3) intrinsics of the image.
        obj_ids: B renderer keys.
        points: (B, P, 3) model points in metres (for the crop boxes).
        poses: (B, 4, 4) initial object-to-camera poses, metres.
        renderer: a ``cir.render.Renderer`` knowing every obj_id.
        estimator: proposes correspondence revisions (DIS, oracle, network).
        config: loop sizes, with the crop size decided (``config.crop_size_for(estimator)``;
            the Refiner does it in :func:`cir.refine.estimators.resolve_model`).
        masks: optional (B, H, W) bool masks of the objects in the image (detections or the
            user's); the crops' object masks (RGB-D; RGB too with the authors' conventions).
            None: all ones, as before.
        coarse_estimator: revises the first ``config.coarse_loops`` outer loops (``config.coarse``,
            e.g. DIS); needed when that count is above 0.
    """
    if config.crop_size is None:
        raise ValueError("refine_objects: config.crop_size is None; pass replace(config, "
                         "crop_size=config.crop_size_for(estimator))")
    config = config.validate()
    if config.coarse_loops and coarse_estimator is None:
        raise ValueError(f"refine_objects: config.coarse_loops={config.coarse_loops} needs a coarse_estimator "
                         f"({config.coarse!r})")
    estimators = [coarse_estimator if k < config.coarse_loops else estimator for k in range(config.outer_loops)]
    if config.object_batch is not None and config.object_batch < len(poses):
        chunks = [slice(i, i + config.object_batch) for i in range(0, len(poses), config.object_batch)]
        start = time.perf_counter()
        return _joined(start, _map_chunks(
            lambda c: refine_objects(rgb, depth, K, list(obj_ids)[c], points[c], poses[c], renderer, estimator, config,
                                     masks=None if masks is None else masks[c], coarse_estimator=coarse_estimator),
            chunks, estimators, renderer, parallel=config.parallel_batches))
    rgb_only = depth is None
    clock = _Clock()
    start = time.perf_counter()
    G = poses.detach().to(torch.float64).clone()
    history: list[torch.Tensor] = []
    stalled = torch.zeros(len(G), dtype=torch.bool)
    iterations = torch.zeros(len(G), dtype=torch.long)
    finished = torch.zeros(len(G), dtype=torch.bool)  # stop_mm / skip_mm: no further outer loop for these
    skip_limit_mm = skip_limits_mm(config, points)
    adaptive = config.stop_mm is not None or skip_limit_mm is not None
    w_r2i = render_mask = None
    rev: Revision | None = None
    boxes = None
    crop_size = tuple(config.crop_size)
    for outer, ((N, inner_loops), est) in enumerate(zip(config.loops(rgb_only), estimators)):
        if finished.all():
            break
        solver, conventions = solver_settings(est, rgb_only), conventions_for(est)
        fine = outer >= config.coarse_loops  # the adaptive stops judge the fine loops only
        crop_size = config.crop_size_of_loop(outer)
        made = make_pairs(rgb, depth, K, G, points, obj_ids, renderer, crop_size=crop_size, num_views=N,
                          stride=config.stride, clock=clock, masks=masks, conventions=conventions)
        boxes, render_mask = made.boxes, made.pairs.render_mask
        state = begin(est, made.pairs, clock=clock)
        G_outer, settled = G, finished.clone()
        window = deque(maxlen=config.skip_window)  # the poses before the loop's last skip_window iterations
        for it in range(inner_loops):
            window.append(G)
            out = inner_step(est, state, G, solver_steps=config.solver_steps, solver=solver, renderer=renderer,
                             obj_ids=obj_ids, refresh_depth=it + 1 < inner_loops, clock=clock)
            rev, w_r2i = out.revision, out.w_r2i
            stalled |= out.stalled & ~settled
            iterations += (~settled).long()
            if not (adaptive and fine):
                G = out.G
                continue
            G_new = torch.where(settled[:, None, None], G, out.G)  # settled and finished objects keep their pose
            if config.stop_mm is not None:
                settled |= largest_motion_mm(G, G_new, points) < config.stop_mm
            G = G_new
            if settled.all():
                break
        if fine and config.stop_mm is not None:
            finished |= largest_motion_mm(G_outer, G, points) < config.stop_mm
        if fine and skip_limit_mm is not None:
            finished |= largest_motion_mm(window[0], G, points) < skip_limit_mm
        history.append(G.clone())
    scores = _score(w_r2i, render_mask) if w_r2i is not None else torch.zeros(len(G))
    timings = dict(clock.t)
    timings["total"] = time.perf_counter() - start
    extras = None if rev is None else rev.extras
    return LoopResult(poses=G, scores=scores, timings=timings, history=history,
                      extras=extras, boxes=boxes, confidence=_confidence(extras), crop_size=crop_size,
                      stalled=stalled, iterations=iterations)


def _map_chunks(refine_chunk: Callable[[slice], LoopResult], chunks: list[slice],
                estimators: Sequence[Any], renderer: Any, parallel: bool = True) -> list[LoopResult]:
    """The chunks' results in order. With T > 1 torch threads, estimators (every one the loop runs) and a
    renderer that say they are ``thread_safe``, chunks refine side by side in T threads of one torch thread each:
    small per-object maps keep two cores busier that way than split inside each operation, and each
    chunk's result is the one-thread result, to the bit."""
    threads = torch.get_num_threads()
    workers = min(threads, len(chunks))
    if workers < 2 or not (parallel and all(getattr(e, "thread_safe", False) for e in estimators)
                           and getattr(renderer, "thread_safe", False)):
        return [refine_chunk(c) for c in chunks]
    from ..render.context import lent_context  # here: cir.render loads pyrender

    torch.set_num_threads(1)
    try:
        with lent_context(), ThreadPoolExecutor(max_workers=workers, initializer=torch.set_num_threads,
                                                initargs=(1,)) as pool:  # the workers render
            return list(pool.map(refine_chunk, chunks))
    finally:
        torch.set_num_threads(threads)


def skip_limits_mm(config: RefineConfig, points: torch.Tensor) -> torch.Tensor | float | None:
    """The motion (mm) under which an object skips its remaining outer loops: ``skip_mm``, or (B,)
    ``skip_fraction`` of each object's diameter (that of its model points); None without a skip."""
    if config.skip_fraction is None:
        return config.skip_mm
    diameters = torch.tensor([mesh_diameter(p.numpy()) for p in points.detach().cpu()], dtype=torch.float64)
    return 1e3 * config.skip_fraction * diameters


def largest_motion_mm(G0: torch.Tensor, G1: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """(B,) the largest distance in millimetres any model point (B, P, 3) moves from pose G0 to G1."""
    dR = (G1[:, :3, :3] - G0[:, :3, :3]).to(points.dtype)
    dt = (G1[:, :3, 3] - G0[:, :3, 3]).to(points.dtype)
    return 1e3 * (points @ dR.transpose(1, 2) + dt[:, None]).norm(dim=-1).amax(dim=1)


def _joined(start: float, parts: list[LoopResult]) -> LoopResult:
    """One LoopResult from those of consecutive chunks of the objects (``object_batch``), begun at
    ``start`` (perf_counter): the total is the wall time since, the stages sum the chunks' (which
    overlap when the chunks ran side by side)."""
    cat = lambda xs: torch.cat(xs) if all(x is not None for x in xs) else None  # noqa: E731
    longest = max(len(p.history) for p in parts)
    history = [torch.cat([p.history[min(k, len(p.history) - 1)] for p in parts]) for k in range(longest)]
    timings = {k: sum(p.timings.get(k, 0.0) for p in parts) for k in parts[0].timings}
    timings["total"] = time.perf_counter() - start
    # chunks may end in loops of different crop sizes (early_crop_size with skip_mm): their
    # (B, N, h, w) maps join on the grid of the largest
    crop_size = max((p.crop_size for p in parts), key=lambda wh: wh[0] * wh[1])
    on_grid = lambda x, p: _on_grid(x, crop_size, p.crop_size) if x.dim() == 4 else x  # noqa: E731
    extras = None
    if all(p.extras for p in parts):  # per-object tensors joined; other entries from the last chunk
        extras = dict(parts[-1].extras)
        for k, v in parts[-1].extras.items():
            if isinstance(v, torch.Tensor) and all(isinstance(p.extras.get(k), torch.Tensor) for p in parts) \
                    and all(p.extras[k].dim() > 0 and len(p.extras[k]) == len(p.poses) for p in parts):
                extras[k] = _cat_objects([on_grid(p.extras[k], p) for p in parts])
    confidence = None
    if all(p.confidence is not None for p in parts):
        confidence = {d: _cat_objects([on_grid(p.confidence[d], p) for p in parts]) for d in ("r2i", "i2r")}
    return LoopResult(poses=cat([p.poses for p in parts]), scores=cat([p.scores for p in parts]), timings=timings,
                      history=history, extras=extras, boxes=cat([p.boxes for p in parts]), confidence=confidence,
                      crop_size=crop_size, stalled=cat([p.stalled for p in parts]),
                      iterations=cat([p.iterations for p in parts]))


def _on_grid(maps: torch.Tensor, crop_size: tuple[int, int], own: tuple[int, int]) -> torch.Tensor:
    """(B, N, h, w) maps of crops at ``own`` size resampled onto the grid of ``crop_size`` crops of the
    same boxes (bilinear; for display, like the maps themselves)."""
    if tuple(own) == tuple(crop_size):
        return maps
    B, N, h, w = maps.shape
    scale = (crop_size[1] / own[1], crop_size[0] / own[0])
    size = (round(h * scale[0]), round(w * scale[1]))
    out = torch.nn.functional.interpolate(maps.reshape(B * N, 1, h, w).float(), size=size, mode="bilinear",
                                          align_corners=False)
    return out.reshape(B, N, *size).to(maps.dtype)


def _cat_objects(parts: list[torch.Tensor]) -> torch.Tensor:
    """Per-object tensors (B_k, N_k, ...) of consecutive chunks joined along the objects. Chunks whose
    last outer loop had different view counts (per-loop ``num_views`` with ``skip_mm``) keep the
    views they share: the first ones, the estimate's view first."""
    if all(p.dim() >= 2 for p in parts) and len({p.shape[2:] for p in parts}) == 1:
        n = min(p.shape[1] for p in parts)
        parts = [p[:, :n] for p in parts]
    return torch.cat(parts)


def _confidence(extras: dict[str, Any] | None) -> dict[str, torch.Tensor] | None:
    # only estimators that report both maps (cir.model.NetworkEstimator); DIS and the oracle do not
    if not extras or not all(isinstance(extras.get(f"confidence_{d}"), torch.Tensor) for d in ("r2i", "i2r")):
        return None
    return {d: extras[f"confidence_{d}"].detach().to("cpu", torch.float32).clone() for d in ("r2i", "i2r")}
