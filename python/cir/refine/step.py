"""One refinement step, shared by inference (``cir.refine.loop``) and training (``cir.train.step``).

An outer iteration starts with :func:`make_pairs` (crop, render the views, move
everything onto the 1/4 correspondence grid) and :func:`begin` (the estimator's
per-outer state). Each inner iteration is one :func:`inner_step`::

    induced correspondences of G, both ways
    revision = estimator.revise(...)
    mask the weights, BD-PnP            -> the new G
    RGB: re-render the crop depth at the new G (the solver's depth update is discarded)

Training differs only in keeping the graph (the network in training mode, the
pose optionally detached between steps) and in collecting every step's output.
"""
from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass
from typing import Any, Callable, ContextManager, Hashable, Sequence

import torch

from ..data.crops import crop_inputs
from ..correspondence import CorrespondenceEstimator, PairBatch, Revision
from ..geometry import inverse_depth
from ..ops import bdpnp
from .induced import induced
from .views import grid_intrinsics, render_depth_on_grid, render_poses, render_views, to_grid

Clock = Callable[[str], ContextManager]  # clock(stage) times a block under a stage name


def _no_clock(stage: str) -> ContextManager:
    return nullcontext()


@dataclass
class Pairs:
    """What :func:`make_pairs` builds for one outer iteration."""

    pairs: PairBatch
    boxes: torch.Tensor  # (B, 4) crop boxes in image pixels
    crop_K: torch.Tensor  # (B, 3, 3) full-resolution crop intrinsics
    stride: int


def make_pairs(rgb: torch.Tensor, depth: torch.Tensor | None, K: torch.Tensor, G: torch.Tensor,
               points: torch.Tensor, obj_ids: Sequence[Hashable], renderer: Any, *, crop_size: tuple[int, int],
               num_views: int, stride: int = 4, clock: Clock = _no_clock) -> Pairs:
    """Crop around each pose G (B, 4, 4), render ``num_views`` views about it, subsample onto the grid.

    ``rgb`` (3, H, W) or (B, 3, H, W) and ``depth`` (H, W) / (B, H, W) metres, or None for RGB
    mode, where the crop's depth is the render at G itself (view 0).
    """
    rgb_only = depth is None
    with clock("crop"):
        crops = crop_inputs(rgb, K, G, points, depth=depth, size=crop_size)
        K4 = grid_intrinsics(crops.K, stride)
    with clock("render"):
        Gr = render_poses(G, num_views)
        renders = render_views(renderer, obj_ids, Gr, crops.K, crop_size)
        render_invd = inverse_depth(to_grid(renders.depth, stride))
        render_mask = render_invd > 0
        if rgb_only:
            crop_invd = render_invd[:, 0].clone()  # view 0 is the current pose itself
            crop_mask = render_mask[:, 0].clone()
        else:
            crop_invd = inverse_depth(to_grid(crops.depth.to(torch.float64), stride))
            crop_mask = torch.ones_like(crop_invd, dtype=torch.bool)
    pairs = PairBatch(crop_rgb=crops.rgb, crop_invd=crop_invd, crop_mask=crop_mask, render_rgb=renders.rgb,
                      render_invd=render_invd, render_mask=render_mask, K=K4, Gr=Gr, rgb_only=rgb_only)
    return Pairs(pairs=pairs, boxes=crops.boxes, crop_K=crops.K, stride=stride)


@dataclass
class InnerState:
    """What changes between inner iterations of one outer iteration."""

    pairs: PairBatch
    estimator_state: Any  # the estimator's own (features, pyramids, hidden state)
    crop_invd: torch.Tensor  # (B, H4, W4): RGB mode re-renders it at every new pose
    crop_mask: torch.Tensor  # (B, H4, W4) bool


@dataclass
class StepOutput:
    G: torch.Tensor  # (B, 4, 4) the pose after BD-PnP
    revision: Revision
    w_r2i: torch.Tensor  # (B, N, H4, W4, 3) the masked render->image weights the solver used
    stalled: torch.Tensor  # (B,) bool: the solver left the pose unchanged (singular or empty system)


def begin(estimator: CorrespondenceEstimator, pairs: PairBatch, clock: Clock = _no_clock) -> InnerState:
    with clock("flow"):
        state = estimator.begin(pairs)
    return InnerState(pairs=pairs, estimator_state=state, crop_invd=pairs.crop_invd, crop_mask=pairs.crop_mask)


def mask_weights(rev: Revision, render_mask: torch.Tensor, crop_ok: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    # Only pixels that exist on each side can constrain the pose, whatever the estimator says.
    w_r2i = rev.w_r2i * render_mask[..., None]
    w_i2r = rev.w_i2r * crop_ok[:, None, ..., None]
    return w_r2i.clamp(min=0), w_i2r.clamp(min=0)


def solve_pose(G: torch.Tensor, pairs: PairBatch, crop_invd: torch.Tensor, crop_mask: torch.Tensor, rev: Revision,
               *, iters: int, **solver: Any) -> tuple[torch.Tensor, torch.Tensor]:
    """BD-PnP on one revision; returns (G, masked render->image weights).

    In RGB mode the crop depth is a solver variable, damped by the estimator's learned
    ``depth_damping`` when it reports one (the network's aggregation head).
    """
    rgb_only = pairs.rgb_only
    w_r2i, w_i2r = mask_weights(rev, pairs.render_mask, crop_mask & (crop_invd > 0))
    damping = rev.extras.get("depth_damping") if rgb_only and rev.extras else None
    dt = G.dtype
    G = bdpnp(G, pairs.Gr, pairs.K, pairs.render_invd, rev.tgt_r2i.to(dt), w_r2i.to(dt), crop_invd,
              rev.tgt_i2r.to(dt), w_i2r.to(dt), iters=iters, depth_as_variable=rgb_only,
              depth_damping=None if damping is None else damping.to(dt), **solver)
    return G, w_r2i


def inner_step(estimator: CorrespondenceEstimator, state: InnerState, G: torch.Tensor, *, solver_steps: int,
               solver: dict | None = None, renderer: Any = None, obj_ids: Sequence[Hashable] = (),
               refresh_depth: bool = True, clock: Clock = _no_clock) -> StepOutput:
    """One inner iteration from pose G (B, 4, 4): revise, solve, and in RGB mode re-render the crop depth.

    ``solver``: extra ``cir.ops.bdpnp`` keywords (the estimator's damping, a backend).
    ``refresh_depth=False`` skips the RGB re-render (the last step of an outer loop needs none).
    """
    pairs = state.pairs
    with clock("solve"):
        ind_r2i, ind_i2r = induced(G, pairs.Gr, pairs.K, pairs.render_invd, state.crop_invd)
    with clock("flow"):
        rev = estimator.revise(state.estimator_state, G, ind_r2i, ind_i2r)
    with clock("solve"):
        G_new, w_r2i = solve_pose(G, pairs, state.crop_invd, state.crop_mask, rev, iters=solver_steps,
                                  **(solver or {}))
        stalled = (G_new.detach() == G.detach()).flatten(1).all(dim=1)
    if pairs.rgb_only and refresh_depth:
        with clock("render"):
            grid = (pairs.crop_invd.shape[-1], pairs.crop_invd.shape[-2])
            state.crop_invd = inverse_depth(render_depth_on_grid(renderer, obj_ids, G_new.detach(), pairs.K, grid))
            state.crop_mask = state.crop_invd > 0
    return StepOutput(G=G_new, revision=rev, w_r2i=w_r2i, stalled=stalled)


def solver_settings(estimator: Any, rgb_only: bool) -> dict:
    """The BD-PnP keywords an estimator names for its weights (the damping it was trained with)."""
    return estimator.solver_settings(rgb_only) if hasattr(estimator, "solver_settings") else {}
