"""Training-free correspondences: OpenCV DIS optical flow between the crop and each render.

``begin`` computes dense flow both ways for every (crop, render) pair, on grey
images at crop resolution, and turns it into fixed targets on the 1/4 grid:

* render -> image: target (u, v) = render pixel + forward flow; target inverse
  depth = the crop's inverse depth at that point (RGB-D only);
* image -> render: target (u, v) = crop pixel + backward flow; target inverse
  depth = the render's inverse depth there.

Base weights keep pixels whose flow survives the forward-backward check, that
land inside the other view, and (image -> render) on the rendered object.
``revise`` re-weights them from the current pose (iteratively re-weighted least
squares): a Cauchy weight on the (u, v) residual and, with a depth sensor, on
the depth disagreement, each with a scale set by the median residual, so that
occluders and flow outliers lose weight as the pose improves.
"""
from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ..correspondence import PairBatch, Revision
from .views import GRID_OFFSET

_PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
            "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}


_flow_objects = threading.local()  # one DIS object per thread and setting: they are stateful, and do not pickle


def _dis_flow(a: np.ndarray, b: np.ndarray, preset: str, finest_scale: int | None) -> np.ndarray:
    """DIS flow from grey image a to b (H, W, 2), with this thread's DIS object for the setting."""
    cache = _flow_objects.__dict__
    key = (preset, finest_scale)
    if key not in cache:
        dis = cv2.DISOpticalFlow_create(_PRESETS[preset])
        if finest_scale is not None:
            dis.setFinestScale(int(finest_scale))
        cache[key] = dis
    return cache[key].calc(a, b, None)


def _grey(rgb: torch.Tensor) -> np.ndarray:
    """(..., 3, H, W) float [0, 1] -> (..., H, W) uint8 luminance."""
    w = torch.tensor([0.299, 0.587, 0.114], dtype=rgb.dtype).view(3, 1, 1)
    return (rgb * w).sum(-3).mul(255).clamp(0, 255).round().to(torch.uint8).numpy()


def _sample_nearest(img: torch.Tensor, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """img (..., H, W) at uv (..., H', W', 2), nearest; returns values and inside-mask."""
    H, W = img.shape[-2:]
    x = uv[..., 0].round().long()
    y = uv[..., 1].round().long()
    inside = (x >= 0) & (x < W) & (y >= 0) & (y < H)
    idx = (y.clamp(0, H - 1) * W + x.clamp(0, W - 1)).flatten(-2)
    vals = torch.gather(img.flatten(-2), -1, idx).view(uv.shape[:-1])
    return torch.where(inside, vals, torch.zeros_like(vals)), inside


def _sample_flow(flow: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """flow (H, W, 2) bilinear at full-res pixel coordinates uv (h, w, 2)."""
    return cv2.remap(flow, uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(1e4, 1e4))


@dataclass
class _State:
    pairs: PairBatch
    tgt_r2i: torch.Tensor
    base_r2i: torch.Tensor  # (B, N, H4, W4, 3)
    tgt_i2r: torch.Tensor
    base_i2r: torch.Tensor
    depth_scale: torch.Tensor  # (B,) weight of an inverse-depth residual relative to a pixel


class DisEstimator:
    """DIS optical flow as the correspondence proposer (``cir.Refiner(model="dis")``).

    Args:
        preset: OpenCV DIS preset, ``"ultrafast"``, ``"fast"`` or ``"medium"``.
        fb_threshold: forward-backward disagreement (full-resolution pixels) at
            which the base weight falls to 1/2.
        depth_weight: weight of inverse-depth residuals, relative to (u, v) residuals,
            in units where a depth error counts like the same lateral error.
        robust: re-weight by the current pose's residuals in ``revise`` (IRLS).
        composite: draw each render over the crop before the flow, so that the
            renders' empty background does not pull the flow.
        finest_scale: DIS's finest pyramid level (the preset's by default; 0 = full
            resolution, about twice slower for a small gain).
        threads: how many (crop, render) pairs' flows run at once; None follows
            ``torch.get_num_threads()``. Each pair's flows are the same whatever the count.
    """

    thread_safe = True  # its DIS objects are per thread: objects may refine side by side

    def __init__(self, preset: str = "medium", fb_threshold: float = 1.0, depth_weight: float = 1.0,
                 robust: bool = True, composite: bool = True, finest_scale: int | None = None,
                 threads: int | None = None):
        if preset not in _PRESETS:
            raise ValueError(f"DisEstimator: preset must be one of {sorted(_PRESETS)}, got {preset!r}")
        if threads is not None and not (isinstance(threads, int) and not isinstance(threads, bool) and threads >= 1):
            raise ValueError(f"DisEstimator: threads must be None or an int >= 1, got {threads!r}")
        self.preset = preset
        self.fb_threshold = float(fb_threshold)
        self.depth_weight = float(depth_weight)
        self.robust = robust
        self.composite = composite
        self.finest_scale = finest_scale
        self.threads = threads

    def _flow(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return _dis_flow(a, b, self.preset, self.finest_scale)

    def _pair_flows(self, render_g: np.ndarray, crop_g: np.ndarray, s: int, grid_full: np.ndarray):
        """Flows of one (render, crop) pair on the grid, forward and backward, and their
        forward-backward disagreements."""
        f_ri = self._flow(render_g, crop_g)  # render pixel -> crop
        f_ir = self._flow(crop_g, render_g)  # crop pixel -> render
        ff = f_ri[GRID_OFFSET::s, GRID_OFFSET::s]
        bb = f_ir[GRID_OFFSET::s, GRID_OFFSET::s]
        fb_f = np.linalg.norm(ff + _sample_flow(f_ir, grid_full + ff), axis=-1)
        fb_b = np.linalg.norm(bb + _sample_flow(f_ri, grid_full + bb), axis=-1)
        return ff, bb, fb_f, fb_b

    def begin(self, pairs: PairBatch) -> _State:
        B, N, _, Hc, Wc = pairs.render_rgb.shape
        H4, W4 = pairs.render_invd.shape[-2:]
        s = Hc // H4
        dtype = torch.float64
        crop_rgb = pairs.crop_rgb.float()
        render_rgb = pairs.render_rgb.float()
        if self.composite:
            full_mask = torch.nn.functional.interpolate(pairs.render_mask.float(), size=(Hc, Wc), mode="nearest")
            render_rgb = render_rgb * full_mask[:, :, None] + crop_rgb[:, None] * (1 - full_mask[:, :, None])
        crop_g = _grey(crop_rgb)
        render_g = _grey(render_rgb)
        # grid pixel j sits at full-resolution pixel s*j + offset
        ys, xs = np.meshgrid(np.arange(H4) * s + GRID_OFFSET, np.arange(W4) * s + GRID_OFFSET, indexing="ij")
        grid_full = np.stack([xs, ys], -1).astype(np.float32)
        fwd = np.zeros((B, N, H4, W4, 2), np.float32)
        bwd = np.zeros((B, N, H4, W4, 2), np.float32)
        fb_f = np.zeros((B, N, H4, W4), np.float32)
        fb_b = np.zeros((B, N, H4, W4), np.float32)
        pairs_bn = [(b, n) for b in range(B) for n in range(N)]
        one_pair = lambda bn: self._pair_flows(render_g[bn[0], bn[1]], crop_g[bn[0]], s, grid_full)  # noqa: E731
        threads = min(self.threads or torch.get_num_threads(), len(pairs_bn))
        if threads > 1:  # OpenCV releases the GIL in the flow: the pairs run side by side
            with ThreadPoolExecutor(max_workers=threads) as pool:
                flows = list(pool.map(one_pair, pairs_bn))
        else:
            flows = [one_pair(bn) for bn in pairs_bn]
        for (b, n), (ff, bb, ef, eb) in zip(pairs_bn, flows):
            fwd[b, n], bwd[b, n], fb_f[b, n], fb_b[b, n] = ff, bb, ef, eb
        grid = torch.from_numpy((grid_full - GRID_OFFSET) / s).to(dtype)
        tgt_uv_r2i = grid + torch.from_numpy(fwd).to(dtype) / s
        tgt_uv_i2r = grid + torch.from_numpy(bwd).to(dtype) / s
        soft = lambda e: 1.0 / (1.0 + (torch.from_numpy(e).to(dtype) / self.fb_threshold) ** 2)
        ok_f, ok_b = soft(fb_f), soft(fb_b)

        crop_invd = pairs.crop_invd.to(dtype)[:, None].expand(B, N, H4, W4)
        d_r2i, in_crop = _sample_nearest(crop_invd, tgt_uv_r2i)
        d_i2r, in_render = _sample_nearest(pairs.render_invd.to(dtype), tgt_uv_i2r)
        on_render = d_i2r > 0

        base_uv_r2i = ok_f * in_crop
        base_d_r2i = base_uv_r2i * (d_r2i > 0) * (0.0 if pairs.rgb_only else 1.0)  # crop depth rendered: no information
        base_uv_i2r = ok_b * in_render * on_render
        base_d_i2r = base_uv_i2r
        # (f z)^2 makes an inverse-depth error weigh like the same lateral error (see the class doc)
        z = 1.0 / pairs.render_invd[:, 0].to(dtype).clamp(min=1e-6)
        zmed = torch.stack([zb[m].median() if m.any() else zb.new_tensor(1.0) for zb, m in zip(z, pairs.render_mask[:, 0])])
        depth_scale = self.depth_weight * (pairs.K[:, 0, 0].to(dtype) * zmed) ** 2
        return _State(
            pairs,
            torch.cat([tgt_uv_r2i, d_r2i[..., None]], -1),
            torch.stack([base_uv_r2i, base_uv_r2i, base_d_r2i], -1),
            torch.cat([tgt_uv_i2r, d_i2r[..., None]], -1),
            torch.stack([base_uv_i2r, base_uv_i2r, base_d_i2r], -1),
            depth_scale,
        )

    @staticmethod
    def _cauchy(res: torch.Tensor, active: torch.Tensor, floor: float) -> torch.Tensor:
        """1 / (1 + (r / sigma)^2) with sigma = max(floor, 1.5 x median of the active |r|) per object."""
        B = res.shape[0]
        sig = []
        for b in range(B):
            r = res[b][active[b]]
            sig.append(max(floor, 1.5 * float(r.median())) if r.numel() else floor)
        sigma = res.new_tensor(sig).view(B, *([1] * (res.ndim - 1)))
        return 1.0 / (1.0 + (res / sigma) ** 2)

    def revise(self, state: _State, G, induced_r2i, induced_i2r) -> Revision:
        w_r2i, w_i2r = state.base_r2i.clone(), state.base_i2r.clone()
        if self.robust:
            for w, tgt, ind in ((w_r2i, state.tgt_r2i, induced_r2i), (w_i2r, state.tgt_i2r, induced_i2r)):
                r_uv = (tgt[..., :2] - ind[..., :2]).norm(dim=-1)
                act = w[..., 0] > 0.5
                w[..., :2] *= self._cauchy(r_uv, act, 0.5)[..., None]
                # depth disagreement in metres (~ inverse-depth residual / inverse depth^2)
                inv = ind[..., 2].clamp(min=1e-6)
                r_z = ((tgt[..., 2] - ind[..., 2]) / inv ** 2).abs()
                act_d = (w[..., 2] > 0.25) & (ind[..., 2] > 0)
                w[..., 2] *= self._cauchy(r_z, act_d, 0.005)
        scale = state.depth_scale.view(-1, 1, 1, 1)
        w_r2i[..., 2] *= scale
        w_i2r[..., 2] *= scale
        return Revision(state.tgt_r2i, w_r2i, state.tgt_i2r, w_i2r, extras={"fb_r2i": state.base_r2i[..., 0]})
