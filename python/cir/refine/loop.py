"""The coupled iterative refinement loop (outer: crop and render; inner: revise and solve).

For the B objects of one image at once::

    for each outer loop:
        crop the image (and depth) around each object at its current pose
        render N views around the pose; subsample everything onto the 1/4 grid
        state = estimator.begin(pairs)
        for each inner loop:
            induced correspondences of the current pose, both ways
            revision = estimator.revise(state, G, induced_r2i, induced_i2r)
            G = BD-PnP(G, revision)           (RGB: crop depth as a variable, update discarded)
            RGB: re-render the crop depth at the new pose

The crop camera differs from the image camera only by its intrinsics, so the
object-to-crop-camera pose is the object-to-camera pose itself.
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import Any, Hashable, Sequence

import torch

from ..data.crops import crop_inputs
from ..ops import bdpnp
from .estimator import CorrespondenceEstimator, PairBatch, Revision
from .induced import induced
from .presets import RefineConfig
from .views import grid_intrinsics, inverse_depth, render_depth_on_grid, render_poses, render_views, to_grid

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


def _mask_weights(rev: Revision, render_mask: torch.Tensor, crop_ok: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    # Only pixels that exist on each side can constrain the pose, whatever the estimator says.
    w_r2i = rev.w_r2i * render_mask[..., None]
    w_i2r = rev.w_i2r * crop_ok[:, None, ..., None]
    return w_r2i.clamp(min=0), w_i2r.clamp(min=0)


def solve_pose(G: torch.Tensor, Gr: torch.Tensor, K: torch.Tensor, render_invd: torch.Tensor,
               render_mask: torch.Tensor, crop_invd: torch.Tensor, crop_mask: torch.Tensor, rev: Revision, *,
               iters: int, rgb_only: bool, **solver: Any) -> tuple[torch.Tensor, torch.Tensor]:
    """BD-PnP on one revision (inference and training share it); returns (G, masked render->image weights).

    In RGB mode the crop depth is a solver variable, damped by the estimator's learned
    ``depth_damping`` when it reports one (the network's aggregation head).
    """
    w_r2i, w_i2r = _mask_weights(rev, render_mask, crop_mask & (crop_invd > 0))
    damping = rev.extras.get("depth_damping") if rgb_only and rev.extras else None
    G = bdpnp(G, Gr, K, render_invd, rev.tgt_r2i.to(G.dtype), w_r2i.to(G.dtype), crop_invd,
              rev.tgt_i2r.to(G.dtype), w_i2r.to(G.dtype), iters=iters, depth_as_variable=rgb_only,
              depth_damping=None if damping is None else damping.to(G.dtype), **solver)
    return G, w_r2i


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
        config: loop sizes; ``crop_size=None`` takes the estimator's network size (else 320 x 240).
    """
    config = replace(config, crop_size=config.crop_size_for(estimator)).validate()
    rgb_only = depth is None
    # an estimator may name the solver damping its weights were trained with
    solver = estimator.solver_settings(rgb_only) if hasattr(estimator, "solver_settings") else {}
    N = config.views_for(rgb_only)
    size = config.crop_size
    s = config.stride
    grid_size = (size[0] // s, size[1] // s)
    clock = _Clock()
    start = time.perf_counter()
    G = poses.detach().to(torch.float64).clone()
    history: list[torch.Tensor] = []
    w_r2i = render_mask = None
    rev: Revision | None = None
    boxes = None
    for _ in range(config.outer_loops):
        with clock("crop"):
            crops = crop_inputs(rgb, K, G, points, depth=depth, size=size)
            boxes = crops.boxes
            K4 = grid_intrinsics(crops.K, s)
        with clock("render"):
            Gr = render_poses(G, N)
            renders = render_views(renderer, obj_ids, Gr, crops.K, size)
            render_invd = inverse_depth(to_grid(renders.depth, s))
            render_mask = render_invd > 0
            if rgb_only:
                crop_invd = render_invd[:, 0].clone()  # view 0 is the current pose itself
                crop_mask = render_mask[:, 0].clone()
            else:
                crop_invd = inverse_depth(to_grid(crops.depth.to(torch.float64), s))
                crop_mask = torch.ones_like(crop_invd, dtype=torch.bool)
        pairs = PairBatch(crop_rgb=crops.rgb, crop_invd=crop_invd, crop_mask=crop_mask,
                          render_rgb=renders.rgb, render_invd=render_invd, render_mask=render_mask,
                          K=K4, Gr=Gr, rgb_only=rgb_only)
        with clock("flow"):
            state = estimator.begin(pairs)
        for it in range(config.inner_loops):
            with clock("solve"):
                ind_r2i, ind_i2r = induced(G, Gr, K4, render_invd, crop_invd)
            with clock("flow"):
                rev = estimator.revise(state, G, ind_r2i, ind_i2r)
            with clock("solve"):
                G, w_r2i = solve_pose(G, Gr, K4, render_invd, render_mask, crop_invd, crop_mask, rev,
                                      iters=config.solver_steps, rgb_only=rgb_only, **solver)
            if rgb_only and it + 1 < config.inner_loops:
                with clock("render"):
                    # The authors re-render the crop depth at each new pose; the solver's depth update is discarded.
                    crop_invd = inverse_depth(render_depth_on_grid(renderer, obj_ids, G, K4, grid_size))
                    crop_mask = crop_invd > 0
        history.append(G.clone())
    scores = _score(w_r2i, render_mask) if w_r2i is not None else torch.zeros(len(G))
    timings = dict(clock.t)
    timings["total"] = time.perf_counter() - start
    extras = None if rev is None else rev.extras
    return LoopResult(poses=G, scores=scores, timings=timings, history=history,
                      extras=extras, boxes=boxes, confidence=_confidence(extras), crop_size=tuple(size))


def _confidence(extras: dict[str, Any] | None) -> dict[str, torch.Tensor] | None:
    # only estimators that report both maps (cir.model.NetworkEstimator); DIS and the oracle do not
    if not extras or not all(isinstance(extras.get(f"confidence_{d}"), torch.Tensor) for d in ("r2i", "i2r")):
        return None
    return {d: extras[f"confidence_{d}"].detach().to("cpu", torch.float32).clone() for d in ("r2i", "i2r")}
