"""An oracle estimator (tests and benchmarks): correspondences induced by the ground-truth pose.

Its targets are exactly what a perfect correspondence proposer would return,
so the loop (crops, renders, grids, BD-PnP) must then reach the ground truth.
In RGB mode the crop depth the loop holds is rendered at the *current* pose,
so the oracle renders the true depth itself to lift the crop pixels.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Hashable, Sequence

import torch

from ..correspondence import PairBatch, Revision
from ..geometry import inverse_depth
from ..refine import induced as _induced
from ..refine.views import render_depth_on_grid


@dataclass
class _State:
    pairs: PairBatch
    true_invd: torch.Tensor  # (B, H4, W4)


class OracleEstimator:
    """Targets from ``true_poses`` (B, 4, 4); weights 1 where both sides have depth.

    Args:
        true_poses: ground-truth object-to-camera poses, in the loop's object order.
        renderer, obj_ids: to render the true crop depth (needed in RGB mode).
    """

    def __init__(self, true_poses: torch.Tensor, renderer: Any = None, obj_ids: Sequence[Hashable] | None = None):
        self.true_poses = torch.as_tensor(true_poses, dtype=torch.float64)
        self.renderer = renderer
        self.obj_ids = list(obj_ids) if obj_ids is not None else None

    def begin(self, pairs: PairBatch) -> _State:
        if pairs.rgb_only:
            if self.renderer is None or self.obj_ids is None:
                raise ValueError("OracleEstimator: RGB mode needs renderer and obj_ids to render the true crop depth")
            H, W = pairs.crop_invd.shape[-2:]
            true_invd = inverse_depth(render_depth_on_grid(self.renderer, self.obj_ids, self.true_poses, pairs.K, (W, H)))
        else:
            true_invd = pairs.crop_invd
        return _State(pairs, true_invd.to(torch.float64))

    def revise(self, state: _State, G, induced_r2i, induced_i2r) -> Revision:
        p = state.pairs
        Gt = self.true_poses
        tgt_r2i = _induced.induced_r2i(Gt, p.Gr, p.K, p.render_invd)
        # Crop pixels are lifted with the *true* depth: in RGB mode the loop's crop depth is a
        # variable of BD-PnP, which the true (u, v) targets then pull to the truth.
        tgt_i2r = _induced.induced_i2r(Gt, p.Gr, p.K, state.true_invd)
        w_r2i = (p.render_invd > 0)[..., None].to(torch.float64).expand(*tgt_r2i.shape).clone()
        both = (state.true_invd > 0) & (p.crop_invd > 0)
        w_i2r = both[:, None, ..., None].to(torch.float64).expand(*tgt_i2r.shape).clone()
        return Revision(tgt_r2i, w_r2i, tgt_i2r, w_i2r)
