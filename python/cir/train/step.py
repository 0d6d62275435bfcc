"""One training step: crop and render around the perturbed pose, unroll the inner loop, score it.

Pairs and inner steps are the refinement loop's own (:mod:`cir.refine.step`);
training keeps the graph through the network's revisions and BD-PnP's
Gauss-Newton steps and collects every step's pose and targets for the loss.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import torch

from ..correspondence import PairBatch
from ..geometry import inverse_depth
from ..refine.step import begin, inner_step, make_pairs, solver_settings
from ..refine.views import render_depth_on_grid
from .losses import ground_truth_flow, pose_metrics, sequence_loss, stack_symmetries

BACKENDS = ("auto", "native", "torch")
STRIDE = 4
VISIBLE_DEPTH_TOLERANCE_M = 0.02  # a crop pixel shows the object where its depth agrees with the GT render


@dataclass
class TrainConfig:
    """Sizes of one training step (the paper: 1 view, 10 inner iterations, 3 GN steps)."""

    num_views: int = 1
    inner_loops: int = 10
    solver_steps: int = 3
    gamma: float = 0.8  # RAFT's iteration weight
    # The authors' weights (10 on the geodesic, 3.3 on the flow error's mean over u and v; ours sums u and v)
    pose_weight: float = 10.0
    flow_weight: float = 1.65
    backend: str = "auto"  # BD-PnP: "auto" = native on CPU, torch on GPU
    detach_pose: bool = True  # stop gradients through the pose between inner iterations (as RAFT's flow)

    def validate(self) -> "TrainConfig":
        for name in ("num_views", "inner_loops", "solver_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"TrainConfig: {name} must be a positive int, got {v!r}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"TrainConfig: gamma must be in (0, 1], got {self.gamma!r}")
        for name in ("pose_weight", "flow_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"TrainConfig: {name} must be >= 0, got {getattr(self, name)!r}")
        if self.backend not in BACKENDS:
            raise ValueError(f"TrainConfig: backend must be one of {BACKENDS}, got {self.backend!r}")
        return self


@dataclass
class Batch:
    """B training samples; images share one size."""

    rgb: torch.Tensor  # (B, 3, H, W) float [0, 1]
    depth: torch.Tensor | None  # (B, H, W) metres (holes filled), None for RGB
    K: torch.Tensor  # (B, 3, 3)
    obj_ids: list  # B renderer keys
    gt: torch.Tensor  # (B, 4, 4) ground-truth object-to-camera poses
    init: torch.Tensor  # (B, 4, 4) perturbed initial poses

    @classmethod
    def collate(cls, samples: Sequence[Any]) -> "Batch":
        if not samples:
            raise ValueError("Batch.collate: samples must not be empty")
        depths = [s.depth for s in samples]
        if any(d is None for d in depths) and not all(d is None for d in depths):
            raise ValueError("Batch.collate: either every sample has depth or none does")
        t = lambda xs, dt=torch.float64: torch.stack([torch.as_tensor(x).to(dt) for x in xs])  # noqa: E731
        return cls(rgb=t([s.rgb for s in samples], torch.float32),
                   depth=None if depths[0] is None else t(depths),
                   K=t([s.K for s in samples]), obj_ids=[s.obj_id for s in samples],
                   gt=t([s.gt for s in samples]), init=t([s.init for s in samples]))


def prepare_pairs(batch: Batch, renderer: Any, points: torch.Tensor, crop_size: tuple[int, int], num_views: int):
    """The loop's pairs at the initial pose, and the ground truth's object depth on the grid."""
    pairs = make_pairs(batch.rgb, batch.depth, batch.K, batch.init, points, batch.obj_ids, renderer,
                       crop_size=crop_size, num_views=num_views, stride=STRIDE).pairs
    grid = (crop_size[0] // STRIDE, crop_size[1] // STRIDE)
    gt_invd = inverse_depth(render_depth_on_grid(renderer, batch.obj_ids, batch.gt, pairs.K, grid))
    return pairs, gt_invd, _visible(pairs, gt_invd)


def _visible(pairs: PairBatch, gt_invd: torch.Tensor) -> torch.Tensor:
    """(B, H4, W4) crop pixels that show the object: where the sensor agrees with the GT render."""
    if pairs.rgb_only:
        return gt_invd > 0
    both = (pairs.crop_invd > 0) & (gt_invd > 0)
    safe = lambda d: torch.where(both, d, torch.ones_like(d))  # noqa: E731
    return both & ((1 / safe(pairs.crop_invd) - 1 / safe(gt_invd)).abs() < VISIBLE_DEPTH_TOLERANCE_M)


def _degrees(x: torch.Tensor) -> float:
    return float(x.mean()) * 180 / math.pi


def train_step(estimator: Any, batch: Batch, renderer: Any, points: torch.Tensor, symmetries: Sequence | None,
               config: TrainConfig) -> tuple[torch.Tensor, dict[str, float]]:
    """Forward the unrolled inner loop on ``batch`` and return (scalar loss with graph, metrics).

    Args:
        estimator: a ``cir.model.NetworkEstimator`` whose network is in training mode.
        renderer: knows every obj_id of the batch.
        points: (B, P, 3) model points (crop boxes).
        symmetries: B arrays (S_b, 4, 4) of the objects' symmetries (or None: none).
    """
    config = config.validate()
    size = (estimator.config.crop_width, estimator.config.crop_height)
    pairs, gt_invd, visible = prepare_pairs(batch, renderer, points, size, config.num_views)
    rgb_only = pairs.rgb_only
    if rgb_only != estimator.config.rgb_only:
        raise ValueError(f"train_step: the batch is {'RGB' if rgb_only else 'RGB-D'} but the network config "
                         f"has rgb_only={estimator.config.rgb_only}")
    sym = None if symmetries is None else stack_symmetries(symmetries)
    solver = solver_settings(estimator, rgb_only) | {"backend": config.backend}
    gt_r2i, gt_i2r = ground_truth_flow(batch.gt, sym, pairs.Gr, pairs.K, pairs.render_invd, gt_invd)
    mask_r2i = pairs.render_mask
    mask_i2r = visible[:, None].expand_as(pairs.render_mask)
    state = begin(estimator, pairs)
    G = batch.init.clone()
    poses, revisions = [], []
    for it in range(config.inner_loops):
        out = inner_step(estimator, state, G.detach() if config.detach_pose else G, solver_steps=config.solver_steps,
                         solver=solver, renderer=renderer, obj_ids=batch.obj_ids,
                         refresh_depth=it + 1 < config.inner_loops)
        G = out.G
        poses.append(G)
        revisions.append((out.revision.tgt_r2i, out.revision.tgt_i2r))
    loss, metrics = sequence_loss(poses, revisions, batch.gt, sym, gt_r2i, gt_i2r, mask_r2i, mask_i2r,
                                  gamma=config.gamma, pose_weight=config.pose_weight, flow_weight=config.flow_weight)
    with torch.no_grad():
        t0, r0 = pose_metrics(batch.init, batch.gt, sym)
        t1, r1 = pose_metrics(G.detach(), batch.gt, sym)
    metrics.update(loss=float(loss.detach()), init_mm=float(t0.mean()) * 1000, init_deg=_degrees(r0),
                   final_mm=float(t1.mean()) * 1000, final_deg=_degrees(r1))
    return loss, metrics
