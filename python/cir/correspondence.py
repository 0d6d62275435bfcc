"""The seam between the refinement loop and whatever proposes correspondences.

The refinement step (``cir.refine.step``) owns crops, renders, induced correspondences
and BD-PnP. A correspondence estimator owns how the targets and weights that
BD-PnP fits are obtained: the learned GRU update (``cir.model``), OpenCV DIS
optical flow (``cir.refine.dis``), or an oracle built from the ground truth
(``cir.testing``). All tensors live on the 1/4-resolution correspondence grid
(H4 x W4 = 60 x 80 for 240 x 320 crops) unless named otherwise.

An estimator may also define ``solver_settings(rgb_only) -> dict`` of
``cir.ops.bdpnp`` keywords (e.g. the damping its weights were trained with);
the loop passes them on.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import torch


@dataclass
class PairBatch:
    """Inputs of one outer iteration for B objects, each with N renders."""

    crop_rgb: torch.Tensor  # (B, 3, Hc, Wc) float in [0, 1], the full-resolution crop
    crop_invd: torch.Tensor  # (B, H4, W4) crop inverse depth (sensor for RGB-D, rendered for RGB), 0 = missing
    crop_mask: torch.Tensor  # (B, H4, W4) bool, where the object is expected in the crop
    render_rgb: torch.Tensor  # (B, N, 3, Hc, Wc) float in [0, 1]
    render_invd: torch.Tensor  # (B, N, H4, W4) render inverse depth, 0 = background
    render_mask: torch.Tensor  # (B, N, H4, W4) bool
    K: torch.Tensor  # (B, 3, 3) intrinsics of the H4 x W4 grid, shared by crop and renders
    Gr: torch.Tensor  # (B, N, 4, 4) render poses (object to crop camera), fixed
    rgb_only: bool = False  # crop_invd was rendered at the current pose (RGB mode)


@dataclass
class Revision:
    """Targets (u, v, inverse depth) and per-component weights for BD-PnP."""

    tgt_r2i: torch.Tensor  # (B, N, H4, W4, 3)
    w_r2i: torch.Tensor  # (B, N, H4, W4, 3), >= 0
    tgt_i2r: torch.Tensor  # (B, N, H4, W4, 3)
    w_i2r: torch.Tensor  # (B, N, H4, W4, 3), >= 0
    extras: dict[str, Any] | None = None  # e.g. confidence maps for visualisation


class CorrespondenceEstimator(Protocol):
    def begin(self, pairs: PairBatch) -> Any:
        """Per-outer-iteration state (features, correlation pyramids, hidden state, ...)."""

    def revise(self, state: Any, G: torch.Tensor, induced_r2i: torch.Tensor, induced_i2r: torch.Tensor) -> Revision:
        """One inner iteration: given the current pose G (B, 4, 4) and the correspondences it
        induces, render->image ``Pi(G Gr^-1 Pi^-1(x_r))`` and image->render ``Pi(Gr G^-1 Pi^-1(x_i))``
        (both (B, N, H4, W4, 3)), propose revised targets and weights."""
