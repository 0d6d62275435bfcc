"""Cheap, batched render-and-compare of many pose hypotheses against one detection.

Every hypothesis is "rendered" at once by splatting the model's surface points into a small
square crop around the detection (``resolution`` cells a side, 40 by default) with a z-buffer
(``torch.scatter_reduce`` ``amin``), one-cell holes closed. No OpenGL, no
per-pose draw call: hundreds of hypotheses cost a few tens of milliseconds on one thread, far
less than one refinement (see benchmarks/bench_estimate.py for the measured figures).

Before scoring, each rotation gets its own translation (:meth:`HypothesisScorer.adjust`): with
depth, its depth is the observed median depth in the mask plus that rotation's own offset from
the visible surface to the centre; without, the depth at which its projected box has the
detection box's size; then it is shifted so that its projected box is centred on the detection's.

Score (in [0, 1], higher is better), per hypothesis, on the crop's cells:

* mask agreement: IoU of the rendered and the detected mask; with depth, rendered cells where
  the sensor sees something clearly in front (an occluder) are not counted against it;
* depth agreement (RGB-D only): over the detected mask's cells with valid depth, the mean of
  ``max(0, 1 - |d_obs - d_render| / tau)`` (0 where the render has no surface), tau = 5 % of
  the diameter plus 5 mm;
* score = IoU (RGB) or (IoU + depth agreement) / 2 (RGB-D);
* appearance, when the observation carries the image's colours: the points carry the model's
  colours (its texture at each sample) into the splat, and the normalised cross-correlation of
  the splatted and the observed colours over the cells both cover (zero below) gets
  ``appearance_weight`` of the score. Silhouettes and depths of a textured cube agree in 24
  rotations; its colours in one. A flat-coloured model has no colour variance and scores 0 in
  every rotation, which leaves their order to the rest.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F


def _min3(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Minimum over each element and its two neighbours along ``dim`` (1 or 2), inf outside."""
    pad = [0, 0, 0, 0]
    pad[2 * (2 - dim)] = pad[2 * (2 - dim) + 1] = 1
    p = F.pad(x, pad, value=math.inf)
    n = x.shape[dim]
    return torch.minimum(torch.minimum(p.narrow(dim, 0, n), p.narrow(dim, 1, n)), p.narrow(dim, 2, n))


def _all3(x: torch.Tensor, dim: int) -> torch.Tensor:
    """True where an element and its two neighbours along ``dim`` all are (False outside)."""
    pad = [0, 0, 0, 0]
    pad[2 * (2 - dim)] = pad[2 * (2 - dim) + 1] = 1
    p = F.pad(x, pad, value=False)
    n = x.shape[dim]
    return p.narrow(dim, 0, n) & p.narrow(dim, 1, n) & p.narrow(dim, 2, n)


@dataclass
class Observation:
    """A detection resampled onto its scoring crop."""

    K: np.ndarray  # (3, 3) crop intrinsics (pixel centres at integers)
    mask: torch.Tensor  # (S, S) bool detected mask (the box when the detection has none)
    depth: torch.Tensor | None  # (S, S) float observed depth, 0 = none; None in RGB mode
    box: np.ndarray  # (4,) detection box x1, y1, x2, y2 (pixel edges, image)
    depth_median: float | None  # median valid depth in the mask, metres
    rgb: torch.Tensor | None = None  # (S, S, 3) float [0, 1] image colours, when given


class HypothesisScorer:
    """Scores (R, t) hypotheses of one object against one detection (see the module docstring).

    Args:
        objects: ``{obj_id: ObjectModel}`` (e.g. :class:`cir.Objects`).
        resolution: side of the square scoring crop in cells.
        n_points: surface points splatted per hypothesis (sampled once per object).
        margin: crop side = margin x the box's larger side.
        appearance_weight: share of the colour agreement in the score (with an observation's colours).
    """

    def __init__(self, objects: Any, resolution: int = 40, n_points: int = 3000, margin: float = 1.4,
                 appearance_weight: float = 0.3):
        if not (isinstance(resolution, int) and 8 <= resolution <= 512):
            raise ValueError(f"resolution must be an int in 8..512, got {resolution!r}")
        if not (isinstance(n_points, int) and n_points >= 100):
            raise ValueError(f"n_points must be an int >= 100, got {n_points!r}")
        self.objects = objects
        self.resolution = resolution
        self.n_points = n_points
        self.margin = float(margin)
        self.appearance_weight = float(appearance_weight)
        self._points: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        self._colours: dict[int, torch.Tensor] = {}

    def points(self, obj_id: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(P, 3) float32 surface points of the object and (V, 3) its convex hull's vertices (whose
        projections bound the object's), both relative to its box centre."""
        if obj_id not in self._points:
            import trimesh

            from .hypotheses import model_centre

            obj = self.objects[obj_id]
            c = model_centre(obj)
            pts, _, colours = trimesh.sample.sample_surface(obj.mesh, self.n_points, seed=0, sample_color=True)
            self._colours[obj_id] = (torch.from_numpy(np.asarray(colours)[:, :3].astype(np.float32) / 255.0)
                                     if colours is not None else torch.full((len(pts), 3), 0.5))
            try:
                hull = np.asarray(obj.mesh.convex_hull.vertices)
            except Exception:  # a flat mesh has no 3D hull: all its vertices
                hull = np.asarray(obj.mesh.vertices)
            self._points[obj_id] = (torch.from_numpy((np.asarray(pts) - c).astype(np.float32)),
                                    torch.from_numpy((hull - c).astype(np.float32)))
        return self._points[obj_id]

    def colours(self, obj_id: int) -> torch.Tensor:
        """(P, 3) float [0, 1] the model's colour at each of :meth:`points`."""
        self.points(obj_id)
        return self._colours[obj_id]

    def _leak(self, obj_id: int) -> float:
        return 0.1 * float(self.objects[obj_id].diameter)

    def rotate(self, obj_id: int, R: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The object's points and hull vertices rotated by each of N rotations: (N, P, 3), (N, V, 3).
        Computed once per detection and shared by :meth:`adjust` and :meth:`score`."""
        pts, hull = self.points(obj_id)
        Rt = R.float().transpose(1, 2)
        return torch.matmul(pts, Rt), torch.matmul(hull, Rt)

    # -- the observation --------------------------------------------------------
    def observe(self, box_xyxy: Any, K: Any, mask: np.ndarray | None, depth: np.ndarray | None,
                rgb: np.ndarray | None = None) -> Observation:
        """Resample a detection (box, optional mask), the depth image and (optional, (H, W, 3) float in
        [0, 1]) the colour image onto the scoring crop."""
        S = self.resolution
        box = np.asarray(box_xyxy, np.float64).reshape(4)
        K = np.asarray(K, np.float64)
        side = self.margin * max(box[2] - box[0], box[3] - box[1])
        x0 = 0.5 * (box[0] + box[2]) - 0.5 * side
        y0 = 0.5 * (box[1] + box[3]) - 0.5 * side
        s = S / side
        Kc = np.array([[K[0, 0] * s, K[0, 1] * s, (K[0, 2] - x0) * s - 0.5],
                       [0.0, K[1, 1] * s, (K[1, 2] - y0) * s - 0.5], [0.0, 0.0, 1.0]])
        cells = (np.arange(S) + 0.5) / s
        us = np.floor(x0 + cells + 0.5).astype(np.int64)  # nearest image pixel of each cell centre
        vs = np.floor(y0 + cells + 0.5).astype(np.int64)
        if mask is not None:
            H, W = mask.shape
        elif depth is not None:
            H, W = depth.shape
        else:
            H, W = None, None
        if mask is not None:
            inside = (vs[:, None] >= 0) & (vs[:, None] < H) & (us[None] >= 0) & (us[None] < W)
            m = np.zeros((S, S), bool)
            vv, uu = np.clip(vs, 0, H - 1), np.clip(us, 0, W - 1)
            m[inside] = mask[np.ix_(vv, uu)][inside]
            if not m.any():  # a mask thinner than a cell: keep its box instead
                mask = None
        if mask is None:
            cu = x0 + cells - 0.5
            cv = y0 + cells - 0.5
            m = ((cv[:, None] >= box[1]) & (cv[:, None] <= box[3]) & (cu[None] >= box[0]) & (cu[None] <= box[2]))
        d_t, med = None, None
        if depth is not None:
            H, W = depth.shape
            inside = (vs[:, None] >= 0) & (vs[:, None] < H) & (us[None] >= 0) & (us[None] < W)
            d = np.zeros((S, S), np.float32)
            vv, uu = np.clip(vs, 0, H - 1), np.clip(us, 0, W - 1)
            d[inside] = depth[np.ix_(vv, uu)][inside]
            d[~np.isfinite(d)] = 0.0
            d_t = torch.from_numpy(d)
            vals = d[m & (d > 0)]
            med = float(np.median(vals)) if len(vals) >= 3 else None
        c_t = None
        if rgb is not None:
            H, W = rgb.shape[:2]
            vv, uu = np.clip(vs, 0, H - 1), np.clip(us, 0, W - 1)
            c_t = torch.from_numpy(np.ascontiguousarray(rgb[np.ix_(vv, uu)], dtype=np.float32))
        return Observation(Kc, torch.from_numpy(m), d_t, box, med, c_t)

    # -- splatting ----------------------------------------------------------------
    def splat(self, Rp: torch.Tensor, t: torch.Tensor, K: np.ndarray, leak: float = 0.02,
              colours: torch.Tensor | None = None):
        """(N, S, S) z-buffer (0 = empty) of rotated points ``Rp`` (N, P, 3) moved to centres
        ``t`` (N, 3), on an S x S grid with intrinsics ``K``; one-cell holes closed, and a cell
        more than ``leak`` metres behind its nearest neighbour taken for a back face. With the
        points' ``colours`` (P, 3), also (N, S, S, 3) the colour of each cell's nearest point and
        (N, S, S) where a point landed (holes have none)."""
        S = self.resolution
        n = Rp.shape[0]
        cam = Rp + t.float()[:, None, :]
        z = cam[..., 2]
        iz = 1.0 / z.clamp_min(1e-6)
        u = torch.round((K[0, 0] * cam[..., 0] + K[0, 1] * cam[..., 1]) * iz + K[0, 2])
        v = torch.round(K[1, 1] * cam[..., 1] * iz + K[1, 2])
        ok = (z > 1e-6) & (u >= 0) & (u < S) & (v >= 0) & (v < S)
        # points off the grid go to one spare cell past the end (no boolean indexing: cheaper)
        flat = torch.where(ok, v * S + u + (torch.arange(n, dtype=u.dtype) * (S * S))[:, None],
                           torch.full_like(u, n * S * S)).long()
        zbuf = torch.full((n * S * S + 1,), math.inf).scatter_reduce(0, flat.view(-1), z.reshape(-1), "amin")
        hit_colour = None
        if colours is not None:  # the colour of a point that won its cell's depth test
            won = ok & (z == zbuf[flat])
            cbuf = torch.zeros(n * S * S + 1, 3)
            cbuf[flat[won]] = colours.expand(n, -1, -1)[won]
            hit_colour = (cbuf[:-1].view(n, S, S, 3), torch.isfinite(zbuf[:-1]).view(n, S, S))
        zbuf = zbuf[:-1].view(n, S, S)
        # close holes (and hide back faces seen through them): a 3x3 min filter (dilation), then
        # the mask eroded back by 3x3; both separable, elementwise
        filled = _min3(_min3(zbuf, 2), 1)
        hit = torch.isfinite(filled)
        keep = _all3(_all3(hit, 2), 1) | torch.isfinite(zbuf)
        # a cell keeps its own depth unless it is far behind its neighbours' (a back face seen
        # through a hole); empty cells inside the silhouette take the neighbours' nearest
        own = torch.isfinite(zbuf) & (zbuf <= filled + leak)
        inner = torch.where(own, zbuf, torch.where(keep, filled, torch.full_like(filled, math.inf)))
        depth = torch.where(torch.isfinite(inner), inner, torch.zeros_like(inner))
        if hit_colour is None:
            return depth
        return depth, hit_colour[0], hit_colour[1] & own

    def projected_boxes(self, hull: torch.Tensor, t: torch.Tensor, K: np.ndarray) -> torch.Tensor:
        """(N, 4) x1, y1, x2, y2 of the projected object (its rotated hull vertices (N, V, 3) moved
        to ``t``), image pixels."""
        cam = hull + t.float()[:, None, :]
        z = cam[..., 2].clamp_min(1e-6)
        u = (K[0, 0] * cam[..., 0] + K[0, 1] * cam[..., 1]) / z + K[0, 2]
        v = K[1, 1] * cam[..., 1] / z + K[1, 2]
        return torch.stack([u.min(1).values - 0.5, v.min(1).values - 0.5, u.max(1).values + 0.5, v.max(1).values + 0.5], 1)

    # -- per-rotation translation ---------------------------------------------------
    def adjust(self, obj_id: int, rotated: tuple[torch.Tensor, torch.Tensor], obs: Observation, t0: np.ndarray,
               K: Any, iterations: int = 2) -> torch.Tensor:
        """(N, 3) centre translations, one per rotation (``rotated``: :meth:`rotate`'s output;
        see the module docstring)."""
        K = np.asarray(K, np.float64)
        Rp, hull = rotated
        n = Rp.shape[0]
        t = torch.as_tensor(np.asarray(t0, np.float64), dtype=torch.float32).reshape(1, 3).repeat(n, 1)
        box = obs.box
        bw, bh = box[2] - box[0], box[3] - box[1]
        du, dv = 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3])
        if obs.depth is not None and obs.depth_median is not None:
            zbuf = self.splat(Rp, t, obs.K, leak=self._leak(obj_id))
            surf = zbuf > 0
            inter = surf & obs.mask[None]
            use = torch.where(inter.flatten(1).any(1)[:, None, None], inter, surf)
            # the rendered surface's median depth where it meets the detected mask (all of it when
            # it does not): this rotation's offset from its visible surface to its centre
            vals = torch.where(use, zbuf, torch.full_like(zbuf, math.nan)).flatten(1)
            med = torch.nanmedian(vals, 1).values
            offset = torch.where(torch.isfinite(med), t[:, 2] - med, torch.zeros_like(med))
            z = obs.depth_median + offset
        else:
            pb = self.projected_boxes(hull, t, K)
            ratio = torch.sqrt((bw * bh) / ((pb[:, 2] - pb[:, 0]) * (pb[:, 3] - pb[:, 1])).clamp_min(1e-6))
            z = t[:, 2] / ratio.clamp(0.5, 2.0)
        z = z.clamp_min(0.05)
        t = torch.stack([(du - K[0, 2]) / K[0, 0] * z, (dv - K[1, 2]) / K[1, 1] * z, z], 1).float()
        for _ in range(iterations):
            pb = self.projected_boxes(hull, t, K)
            pu, pv = 0.5 * (pb[:, 0] + pb[:, 2]), 0.5 * (pb[:, 1] + pb[:, 3])
            t[:, 0] += (du - pu) * t[:, 2] / K[0, 0]
            t[:, 1] += (dv - pv) * t[:, 2] / K[1, 1]
        return t

    # -- the score ----------------------------------------------------------------
    def score(self, obj_id: int, rotated: tuple[torch.Tensor, torch.Tensor], obs: Observation, t: torch.Tensor,
              chunk: int = 256) -> dict[str, torch.Tensor]:
        """Scores of N hypotheses (``rotated``: :meth:`rotate`'s output, ``t`` (N, 3) their centres):
        ``score``, ``iou``, (RGB-D) ``depth`` and (with the observation's colours) ``appearance``,
        each (N,)."""
        Rp = rotated[0]
        parts: dict[str, list] = {"score": [], "iou": [], "depth": [], "appearance": []}
        diameter = float(self.objects[obj_id].diameter)
        tau = 0.05 * diameter + 0.005
        O = obs.mask[None]
        colours = self.colours(obj_id) if obs.rgb is not None and self.appearance_weight > 0 else None
        for s in range(0, Rp.shape[0], chunk):
            splat = self.splat(Rp[s:s + chunk], t[s:s + chunk], obs.K, leak=self._leak(obj_id), colours=colours)
            zbuf = splat[0] if colours is not None else splat
            rend = zbuf > 0
            if obs.depth is not None:
                D = obs.depth[None]
                valid = D > 0
                occluded = rend & valid & (D < zbuf - tau) & ~O
                inter = (rend & O).flatten(1).sum(1).float()
                union = ((rend & ~occluded) | O).flatten(1).sum(1).float()
                iou = inter / union.clamp_min(1)
                fit = torch.where(rend & O & valid, (1 - (D - zbuf).abs() / tau).clamp_min(0), torch.zeros_like(zbuf))
                depth = fit.flatten(1).sum(1) / (O & valid).flatten(1).sum(1).clamp_min(1).float()
                parts["depth"].append(depth)
                parts["score"].append(0.5 * (iou + depth))
            else:
                inter = (rend & O).flatten(1).sum(1).float()
                union = (rend | O).flatten(1).sum(1).float()
                iou = inter / union.clamp_min(1)
                parts["score"].append(iou)
            parts["iou"].append(iou)
            if colours is not None:
                a = self.appearance_weight
                agree = colour_agreement(splat[1], obs.rgb, splat[2] & O)
                parts["appearance"].append(agree)
                parts["score"][-1] = (1 - a) * parts["score"][-1] + a * agree
        return {k: torch.cat(v) for k, v in parts.items() if v}


COLOUR_VARIANCE_FLOOR = 1e-3  # (colour units in [0, 1])^2: below it a render counts as flat-coloured


def colour_agreement(rendered: torch.Tensor, observed: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """(N,) normalised cross-correlation in [0, 1] (negative: 0) of rendered colours (N, S, S, 3) and
    the observed ones (S, S, 3) over ``cells`` (N, S, S); 0 where the render is flat-coloured or
    covers fewer than 4 cells."""
    w = cells.float()[..., None]
    n = w.flatten(1).sum(1).clamp_min(1)
    mean_r = (w * rendered).flatten(1, 2).sum(1) / n[:, None]
    mean_o = (w * observed[None]).flatten(1, 2).sum(1) / n[:, None]
    dr = (rendered - mean_r[:, None, None]) * w
    do = (observed[None] - mean_o[:, None, None]) * w
    var_r = dr.pow(2).flatten(1).sum(1) / n
    var_o = do.pow(2).flatten(1).sum(1) / n
    ncc = (dr * do).flatten(1).sum(1) / n / (var_r * var_o).sqrt().clamp_min(1e-12)
    usable = (var_r > COLOUR_VARIANCE_FLOOR) & (n >= 4)
    return torch.where(usable, ncc.clamp(0, 1), torch.zeros_like(ncc))
