"""MSSD and MSPD for many poses at once, in torch (CPU or CUDA).

Same values as :func:`cir.eval.pose_error.mssd` / ``mspd`` applied pose by
pose, computed much faster. The error is ``min over symmetries s of max over
points p of d(n, s, p)``; evaluating every (pose, symmetry, point) triple is
what makes objects with continuous symmetries (hundreds of symmetries) slow.

We prune instead, exactly: the max over some of the points is a lower bound
of the max over all of them. The points are ordered by farthest-point
sampling, so that every prefix is well spread; bounds on the first 8 points
rank all symmetries, the best-ranked one evaluated on all points gives a
first answer, and a symmetry whose bound is not below the answer cannot win,
so it is dropped. Survivors get bounds on longer prefixes (64, 256, 512
points) before the last few are evaluated on all points. The result is the
same minimum, not an approximation.
"""
from __future__ import annotations

import warnings
from typing import Callable

import numpy as np
import torch

from .pose_error import stack_symmetries
from .validity import ORTHONORMAL_TOL

__all__ = ["mssd_batched", "mspd_batched", "farthest_point_subset"]

# Elements per intermediate tensor; keeps each near 30 MB in float64.
_BUDGET = 1 << 22
# Points of the subset used for the first, cheapest bounds on every symmetry,
# then the sizes of the larger subsets that bound the surviving symmetries.
_COARSE = 8
_LEVELS = (64, 256, 512)
# Symmetric model points are precomputed, (S, P, 3), up to this many elements.
_TABLE = 1 << 22
# Elements of the per-pose point arrays (N, P, 3) held at once (~200 MB in float64).
_POSE_MEMORY = 1 << 25


def farthest_point_subset(pts: np.ndarray, count: int = 64) -> np.ndarray:
    """Indices of ``count`` well-spread points: farthest-point sampling from the point farthest from the centroid."""
    pts = np.asarray(pts, dtype=np.float64)
    if len(pts) <= count:
        return np.arange(len(pts))
    first = int(np.argmax(np.linalg.norm(pts - pts.mean(axis=0), axis=1)))
    chosen = [first]
    gap = np.linalg.norm(pts - pts[first], axis=1)
    for _ in range(count - 1):
        nxt = int(np.argmax(gap))
        chosen.append(nxt)
        gap = np.minimum(gap, np.linalg.norm(pts - pts[nxt], axis=1))
    return np.asarray(chosen)


def _as(x, dtype, device) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x) if not torch.is_tensor(x) else x, dtype=dtype, device=device)


def _poses(R, t, dtype, device, name):
    R = _as(R, dtype, device).reshape(-1, 3, 3)
    t = _as(t, dtype, device).reshape(-1, 3)
    if len(R) != len(t):
        raise ValueError(f"{name}: {len(R)} rotations but {len(t)} translations")
    return R, t


def _valid(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Per pose: finite, orthonormal within the tolerance, det > 0 (as :mod:`cir.eval.validity`)."""
    finite = torch.isfinite(R).flatten(1).all(1) & torch.isfinite(t).all(1)
    Rz = torch.where(finite[:, None, None], R, torch.eye(3, dtype=R.dtype, device=R.device))
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    dev = (Rz.transpose(1, 2) @ Rz - eye).abs().flatten(1).amax(1)
    return finite & (dev <= ORTHONORMAL_TOL) & (torch.linalg.det(Rz) > 0)


def _min_over_symmetries(bounds: Callable, pair_max: Callable, n_poses: int, n_syms: int, n_points: int,
                         device, pose_chunk: int, pair_chunk: int) -> torch.Tensor:
    """``min_s pair_max(n, s, all points)`` for every pose n, with exact pruning.

    The model points are ordered so that every prefix is well spread.
    ``bounds(lo, hi)``: the ``(hi - lo, S)`` maxima over the first
    ``_COARSE`` points for poses lo..hi and every symmetry;
    ``pair_max(n_idx, s_idx, count)``: the maximum over the first ``count``
    points (``None``: all) of each listed (pose, symmetry) pair.

    Coarse bounds for all symmetries; the best-bounded symmetry evaluated in
    full gives a first answer; the surviving symmetries get bounds on longer
    prefixes (``_LEVELS``), the best-bounded of them lowering the answer at
    each level, and those still below the answer are evaluated in full, best
    bound first, until no bound is below the answer.
    """
    def pairs(n_idx, s_idx, count):
        out = [pair_max(n_idx[i:i + pair_chunk], s_idx[i:i + pair_chunk], count)
               for i in range(0, len(n_idx), pair_chunk)]
        return torch.cat(out).to(torch.float64) if out else torch.empty(0, dtype=torch.float64, device=device)

    every = torch.arange(n_poses, device=device)
    if n_poses == 0 or n_syms == 1:
        return pairs(every, torch.zeros_like(every), None)
    bound = torch.cat([bounds(lo, min(lo + pose_chunk, n_poses)) for lo in range(0, n_poses, pose_chunk)])
    bound, cand = bound.to(torch.float64).sort(dim=1)
    best = pairs(every, cand[:, 0], None)
    bound, cand = bound[:, 1:], cand[:, 1:]

    for count in [q for q in _LEVELS if _COARSE < q < n_points] + [None]:
        alive = bound < best[:, None]  # rows are sorted: a prefix of each row
        width = int(alive.sum(dim=1).max())
        if width == 0:
            return best
        bound, cand, alive = bound[:, :width], cand[:, :width], alive[:, :width]
        if count is None:
            break
        n_idx, j = alive.nonzero(as_tuple=True)
        bound = torch.full_like(bound, float("inf"))
        bound[n_idx, j] = pairs(n_idx, cand[n_idx, j], count)
        bound, order = bound.sort(dim=1)
        cand = cand.gather(1, order)
        # The best-bounded survivor, evaluated in full, lowers the answer before the next level.
        first = (bound[:, 0] < best).nonzero().flatten()
        best[first] = torch.minimum(best[first], pairs(first, cand[first, 0], None))
        bound, cand = bound[:, 1:], cand[:, 1:]

    start, step, width = 0, 1, bound.shape[1]
    while start < width:
        active = bound[:, start:start + step] < best[:, None]
        if not bool(active.any()):
            break
        n_idx, j = active.nonzero(as_tuple=True)
        vals = pairs(n_idx, cand[:, start:start + step][n_idx, j], None)
        best.scatter_reduce_(0, n_idx, vals, reduce="amin")
        start, step = start + step, step * 4
    return best


def _finish(name: str, err: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    bad = (~valid).nonzero().flatten()
    if len(bad):
        warnings.warn(f"{name}: {len(bad)} pose(s) with a non-finite or non-orthonormal rotation or translation "
                      f"(indices {bad[:10].tolist()}{'...' if len(bad) > 10 else ''}); counted as misses",
                      RuntimeWarning, stacklevel=3)
    nan = torch.isnan(err) & valid
    if bool(nan.any()):
        warnings.warn(f"{name}: {int(nan.sum())} NaN error(s) (points at depth 0?); counted as misses",
                      RuntimeWarning, stacklevel=3)
    err = err.clone()
    err[~valid | torch.isnan(err)] = float("inf")
    return err


def _setup(R_e, t_e, R_g, t_g, pts, syms, dtype, device, name):
    if device is None:
        device = R_e.device if torch.is_tensor(R_e) else "cpu"
    R_e, t_e = _poses(R_e, t_e, dtype, device, f"{name} estimate")
    R_g, t_g = _poses(R_g, t_g, dtype, device, f"{name} ground truth")
    if len(R_e) != len(R_g):
        raise ValueError(f"{name}: {len(R_e)} estimates but {len(R_g)} ground-truth poses")
    if isinstance(syms, tuple) and len(syms) == 2 and not isinstance(syms[0], dict):
        Rs, ts = syms
    else:
        Rs, ts = stack_symmetries(syms)
    Rs, ts = _as(Rs, dtype, device).reshape(-1, 3, 3), _as(ts, dtype, device).reshape(-1, 3)
    pts_np = pts.detach().cpu().numpy() if torch.is_tensor(pts) else np.asarray(pts, dtype=np.float64)
    pts_np = pts_np.reshape(-1, 3)
    # Reorder the points (the max over all of them doesn't change) so that
    # every prefix is well spread: prefixes give the lower bounds.
    first = farthest_point_subset(pts_np, max(_LEVELS))
    rest = np.setdiff1d(np.arange(len(pts_np)), first)
    pts = _as(pts_np[np.concatenate([first, rest])], dtype, device)
    valid = _valid(R_e, t_e) & _valid(R_g, t_g)
    # Invalid poses are replaced by the identity for the arithmetic, then reported as inf.
    eye = torch.eye(3, dtype=dtype, device=device)
    R_e = torch.where(valid[:, None, None], R_e, eye)
    R_g = torch.where(valid[:, None, None], R_g, eye)
    t_e = torch.where(valid[:, None], t_e, torch.zeros_like(t_e))
    t_g = torch.where(valid[:, None], t_g, torch.zeros_like(t_g))
    return R_e, t_e, R_g, t_g, pts, Rs, ts, valid, device


def _chunk(n_per_item: int) -> int:
    return max(1, _BUDGET // max(1, n_per_item))


def _in_pose_chunks(run: Callable, n_points: int, *per_pose: torch.Tensor) -> torch.Tensor:
    """``run`` on slices of the poses, so per-pose point arrays ``(N, P, 3)`` stay within ``_POSE_MEMORY``."""
    n = len(per_pose[0])
    step = max(1, _POSE_MEMORY // (3 * max(1, n_points)))
    if n <= step:
        return run(*per_pose)
    return torch.cat([run(*(a[i:i + step] for a in per_pose)) for i in range(0, n, step)])


def _symmetric_points(pts: torch.Tensor, Rs: torch.Tensor, ts: torch.Tensor):
    """``q(s_idx, count)``: model points under symmetries s_idx, ``(k, count, 3)``; tabulated when small."""
    if len(Rs) * len(pts) * 3 <= _TABLE:
        table = pts @ Rs.transpose(1, 2) + ts[:, None, :]  # (S, P, 3)
        return lambda s, count: table[s, :count]
    return lambda s, count: pts[:count] @ Rs[s].transpose(1, 2) + ts[s][:, None, :]


def mssd_batched(R_e, t_e, R_g, t_g, pts, syms, *, dtype: torch.dtype = torch.float64,
                 device=None) -> torch.Tensor:
    """MSSD (mm) of N pose pairs.

    Args:
        R_e, t_e: ``(N, 3, 3)`` and ``(N, 3)`` (or ``(N, 3, 1)``) estimates, mm.
        R_g, t_g: the matching ground-truth poses.
        pts: ``(P, 3)`` model points in mm, shared by all poses.
        syms: the list of ``{"R", "t"}`` symmetries, or a pair of stacked
            ``(S, 3, 3)``, ``(S, 3)`` arrays.
        dtype: float64 by default, so values match the per-pose function.
        device: where to compute; defaults to ``R_e``'s device, else CPU.

    Returns an ``(N,)`` float64 tensor; ``inf`` (with one warning) for invalid poses.
    """
    R_e, t_e, R_g, t_g, pts, Rs, ts, valid, device = _setup(
        R_e, t_e, R_g, t_g, pts, syms, dtype, device, "mssd_batched")
    # Distances are invariant under R_g, so compare in the GT-sym model frame:
    # |R_e p + t_e - (R_g (R_s p + t_s) + t_g)| = |R_g^T (R_e p + t_e - t_g) - (R_s p + t_s)|.
    q = _symmetric_points(pts, Rs, ts)
    q_c = q(torch.arange(len(Rs), device=device), _COARSE)  # (S, C, 3)

    def run(R_e, t_e, R_g, t_g):
        u = (pts @ R_e.transpose(1, 2) + (t_e - t_g)[:, None, :]) @ R_g  # (N, P, 3)
        u_c = u[:, :_COARSE]

        def bounds(lo, hi):
            return torch.linalg.vector_norm(u_c[lo:hi, None] - q_c[None], dim=3).amax(dim=2)

        def pair_max(n, s, count):
            return torch.linalg.vector_norm(u[n, :count] - q(s, count), dim=2).amax(dim=1)

        return _min_over_symmetries(bounds, pair_max, len(R_e), len(Rs), len(pts), device,
                                    _chunk(3 * len(Rs) * _COARSE), _chunk(3 * len(pts)))

    err = _in_pose_chunks(run, len(pts), R_e, t_e, R_g, t_g)
    return _finish("mssd_batched", err, valid)


def mspd_batched(R_e, t_e, R_g, t_g, K, pts, syms, *, dtype: torch.dtype = torch.float64,
                 device=None) -> torch.Tensor:
    """MSPD (pixels) of N pose pairs; ``K`` is one 3x3 camera or ``(N, 3, 3)``, one per pose.

    Other arguments and the result as :func:`mssd_batched`.
    """
    R_e, t_e, R_g, t_g, pts, Rs, ts, valid, device = _setup(
        R_e, t_e, R_g, t_g, pts, syms, dtype, device, "mspd_batched")
    K = _as(K, dtype, device).reshape(-1, 3, 3)
    if len(K) not in (1, len(R_e)):
        raise ValueError(f"mspd_batched: {len(K)} cameras for {len(R_e)} poses (give one, or one per pose)")
    K = K.expand(len(R_e), 3, 3)
    q = _symmetric_points(pts, Rs, ts)
    q_c = q(torch.arange(len(Rs), device=device), _COARSE)  # (S, C, 3)
    S, C = q_c.shape[:2]

    def run(R_e, t_e, R_g, t_g, K):
        cam_e = pts @ (K @ R_e).transpose(1, 2) + (K @ t_e[..., None])[..., 0][:, None, :]
        uv_e = cam_e[..., :2] / cam_e[..., 2:3]  # (N, P, 2)
        KR = K @ R_g  # the GT-sym camera point of model point p is KR (R_s p + t_s) + K t_g
        Kt = (K @ t_g[..., None])[..., 0]
        uv_e_c = uv_e[:, :_COARSE]

        def bounds(lo, hi):
            cam = q_c.reshape(1, S * C, 3) @ KR[lo:hi].transpose(1, 2) + Kt[lo:hi, None, :]
            uv = (cam[..., :2] / cam[..., 2:3]).reshape(hi - lo, S, C, 2)
            return torch.linalg.vector_norm(uv_e_c[lo:hi, None] - uv, dim=3).amax(dim=2)

        def pair_max(n, s, count):
            cam = q(s, count) @ KR[n].transpose(1, 2) + Kt[n][:, None, :]
            uv = cam[..., :2] / cam[..., 2:3]
            return torch.linalg.vector_norm(uv_e[n, :count] - uv, dim=2).amax(dim=1)

        return _min_over_symmetries(bounds, pair_max, len(R_e), len(Rs), len(pts), device,
                                    _chunk(6 * S * C), _chunk(6 * len(pts)))

    err = _in_pose_chunks(run, len(pts), R_e, t_e, R_g, t_g, K)
    return _finish("mspd_batched", err, valid)
