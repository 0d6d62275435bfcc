"""BD-PnP: bidirectional, depth-augmented PnP by Gauss-Newton on SE(3).

Solves for the pose ``G0`` of the object in the crop camera given N renders of
known pose ``Gr`` and revised dense correspondences in both directions:

* render -> image: a render pixel (u, v) with inverse depth d > 0 lifts to
  X = Pi^-1(u, v, d); its residual is ``tgt_r2i - Pi(G0 Gr^-1 X)``;
* image -> render: a crop pixel with inverse depth d > 0 lifts to X; its
  residual is ``tgt_i2r - Pi(Gr G0^-1 X)``.

Each residual has three components (u, v, inverse depth) with per-component
weights >= 0. Every step relinearises at the current pose, solves
``(H + lm diag(H) + ep I) delta = J^T W r`` by Cholesky and applies
``G0 <- exp(delta) G0``. With ``depth_as_variable`` (the RGB variant) each crop
pixel's inverse depth is also an unknown of its own image->render residuals;
it is eliminated per pixel by the Schur complement and its update discarded.

Gradients flow to G0, the targets and the weights through all steps. A step
whose system is singular or not finite leaves the pose unchanged.

:func:`bdpnp` checks its inputs fully, including full-tensor scans (finite
values, non-negative weights, positive focal lengths).
:func:`bdpnp_unchecked` skips those scans, for callers such as the refinement
loop's inner step whose inputs were checked once already; it also returns
which steps were solvable.
"""
from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import NamedTuple, Optional

import torch
from torch.autograd.function import once_differentiable

from ..geometry import hat, lift, project, project_jacobian, se3_exp, se3_inv, transform_points
from ._backend import as_numpy, check_finite, check_same, check_tensor, native_module, num_threads, resolve_backend

DEFAULT_ITERS = 10
DEFAULT_LM = 1e-4
DEFAULT_EP = 1e-4
DEFAULT_MIN_DEPTH = 0.05  # metres; points closer to a camera than this are ignored


@dataclass(frozen=True)
class _Options:
    iters: int
    lm: float
    ep: float
    depth_ep: float
    min_depth: float
    depth_as_variable: bool
    use_r2i: bool
    use_i2r: bool
    damp_before_schur: bool = False

    def native(self):
        """The native module's options struct (every field by name)."""
        return native_module().BdpnpOptions(
            iters=self.iters, lm=self.lm, ep=self.ep, depth_ep=self.depth_ep, min_depth=self.min_depth,
            depth_as_variable=self.depth_as_variable, threads=num_threads(),
        )


class BdpnpSolution(NamedTuple):
    """What :func:`bdpnp_unchecked` returns."""

    G: torch.Tensor  # (B, 4, 4) refined poses
    ok: torch.Tensor  # (B, iters) bool: step k's damped system was finite and positive definite (else G stayed)


# ---------------------------------------------------------------- torch twin


def _safe_points(Y: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    safe = torch.zeros_like(Y)
    safe[..., 2] = 1
    return torch.where(valid[..., None], Y, safe)


def _bdpnp_torch(G0, Gr, K, invd_r, tgt_r2i, w_r2i, invd_i, tgt_i2r, w_i2r, depth_damping, o: _Options) -> BdpnpSolution:
    B = G0.shape[0]
    dtype, device = G0.dtype, G0.device
    Gr, K = Gr.detach(), K.detach()
    Kp = K[:, None, None, None]  # broadcasts over (B, N, H, W)
    eye3 = torch.eye(3, dtype=dtype, device=device)
    eye6 = torch.eye(6, dtype=dtype, device=device).expand(B, 6, 6)
    if o.use_r2i:
        X_r, src_r, _ = lift(invd_r.detach(), Kp)[:3]
    if o.use_i2r:
        X_i, src_i, d_i = lift(invd_i.detach()[:, None], Kp)[:3]  # (B, 1, H, W, ...)
        C_i = torch.cat([eye3.expand(*X_i.shape[:-1], 3, 3), -hat(X_i)], dim=-1)  # [I, -[X]x]
    Gr_inv = se3_inv(Gr)
    G = G0
    oks = []
    for _ in range(o.iters):
        Hsys = torch.zeros(B, 6, 6, dtype=dtype, device=device)
        g = torch.zeros(B, 6, dtype=dtype, device=device)
        if o.use_r2i:
            A = G[:, None] @ Gr_inv  # (B, N, 4, 4)
            Y = transform_points(A[:, :, None, None], X_r)
            valid = src_r & (Y[..., 2] > o.min_depth)
            Y = _safe_points(Y, valid)
            Jp = project_jacobian(Y, Kp)
            J = Jp @ torch.cat([eye3.expand(*Y.shape[:-1], 3, 3), -hat(Y)], dim=-1)
            wv = w_r2i * valid[..., None]
            r = tgt_r2i - project(Y, Kp)
            Hsys = Hsys + torch.einsum("bnhwci,bnhwc,bnhwcj->bij", J, wv, J)
            g = g + torch.einsum("bnhwci,bnhwc->bi", J, wv * r)
        if o.use_i2r:
            A = Gr @ se3_inv(G)[:, None]
            RA = A[:, :, None, None, :3, :3]
            Y = transform_points(A[:, :, None, None], X_i)
            valid = src_i & (Y[..., 2] > o.min_depth)
            Y = _safe_points(Y, valid)
            Jp = project_jacobian(Y, Kp)
            J = Jp @ (-RA) @ C_i
            wv = w_i2r * valid[..., None]
            r = tgt_i2r - project(Y, Kp)
            Hsys = Hsys + torch.einsum("bnhwci,bnhwc,bnhwcj->bij", J, wv, J)
            g = g + torch.einsum("bnhwci,bnhwc->bi", J, wv * r)
            if o.depth_as_variable:
                Jd = (Jp @ RA @ (-X_i / d_i[..., None])[..., None])[..., 0]  # d r / d(inverse depth)
                e = torch.einsum("bnhwci,bnhwc->bhwi", J, wv * Jd)
                gd = (wv * Jd * r).sum(dim=(1, 4))
                Hdd = (wv * Jd * Jd).sum(dim=(1, 4))
                # cir damps the reduced system; the authors' order damps the pose block first and
                # leaves the depth-depth entries undamped by lm
                D = Hdd * (1 + (0.0 if o.damp_before_schur else o.lm)) + o.depth_ep
                if depth_damping is not None:
                    D = D + depth_damping
                inv_D = torch.where(D > 0, 1 / torch.where(D > 0, D, torch.ones_like(D)), torch.zeros_like(D))
                schur_H = torch.einsum("bhwi,bhw,bhwj->bij", e, inv_D, e)
                schur_g = torch.einsum("bhwi,bhw->bi", e, inv_D * gd)
                if not o.damp_before_schur:
                    Hsys, g = Hsys - schur_H, g - schur_g
        Hd = Hsys + o.lm * torch.diag_embed(torch.diagonal(Hsys, dim1=-2, dim2=-1)) + o.ep * eye6
        if o.damp_before_schur and o.use_i2r and o.depth_as_variable:
            Hd, g = Hd - schur_H, g - schur_g
        finite = torch.isfinite(Hd).all(dim=(-1, -2)) & torch.isfinite(g).all(dim=-1)
        _, info = torch.linalg.cholesky_ex(torch.where(finite[:, None, None], Hd, eye6).detach())
        ok = finite & (info == 0)
        L = torch.linalg.cholesky(torch.where(ok[:, None, None], Hd, eye6))
        delta = torch.cholesky_solve(torch.where(ok[:, None], g, torch.zeros_like(g))[..., None], L)[..., 0]
        G = se3_exp(delta) @ G
        oks.append(ok)
    return BdpnpSolution(G, torch.stack(oks, dim=1) if oks else torch.zeros(B, 0, dtype=torch.bool, device=device))


# ---------------------------------------------------------------- native


# Inputs the native backward returns gradients for, by name.
_DIFFERENTIABLE = ("G0", "tgt_r2i", "w_r2i", "tgt_i2r", "w_i2r", "depth_damping")


class _BdpnpNative(torch.autograd.Function):
    """The native solver. Tensors travel by name: ``names[i]`` is the input field of ``tensors[i]``."""

    @staticmethod
    def forward(ctx, o: _Options, names: tuple, *tensors):
        tensors = [t.detach().contiguous() for t in tensors]
        inputs = native_module().BdpnpInputs(**{n: t.numpy() for n, t in zip(names, tensors)})
        trace = native_module().bdpnp_forward(inputs=inputs, options=o.native())
        ctx.save_for_backward(*tensors)
        ctx.names, ctx.options, ctx.trace = names, o, trace
        ok = torch.from_numpy(trace.ok)
        ctx.mark_non_differentiable(ok)
        return torch.from_numpy(trace.G), ok

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_G, _grad_ok):
        names = ctx.names
        inputs = native_module().BdpnpInputs(**{n: t.numpy() for n, t in zip(names, ctx.saved_tensors)})
        grads = native_module().bdpnp_backward(
            inputs=inputs, options=ctx.options.native(), trace=ctx.trace, grad_G=as_numpy(grad_G)
        )
        out = [getattr(grads, n) if n in _DIFFERENTIABLE else None for n in names]
        return (None, None, *[torch.from_numpy(g) if g is not None else None for g in out])


# ---------------------------------------------------------------- public API


def bdpnp(
    G0: torch.Tensor,
    Gr: torch.Tensor,
    K: torch.Tensor,
    invd_r: Optional[torch.Tensor],
    tgt_r2i: Optional[torch.Tensor],
    w_r2i: Optional[torch.Tensor],
    invd_i: Optional[torch.Tensor],
    tgt_i2r: Optional[torch.Tensor],
    w_i2r: Optional[torch.Tensor],
    *,
    iters: int = DEFAULT_ITERS,
    lm: float = DEFAULT_LM,
    ep: float = DEFAULT_EP,
    depth_as_variable: bool = False,
    min_depth: float = DEFAULT_MIN_DEPTH,
    depth_damping: Optional[torch.Tensor] = None,
    depth_ep: Optional[float] = None,
    damp_before_schur: bool = False,
    backend: str = "auto",
) -> torch.Tensor:
    """Refine ``G0`` (B, 4, 4) with ``iters`` Gauss-Newton steps of BD-PnP; returns (B, 4, 4).

    Args:
        G0: initial object-to-crop-camera poses (B, 4, 4).
        Gr: render poses (B, N, 4, 4), fixed.
        K: intrinsics (B, 3, 3) of the correspondence grid (shared by crop and renders).
        invd_r: render inverse depths (B, N, H, W), 0 where empty.
        tgt_r2i, w_r2i: render->image targets (u, v, inverse depth) and weights, (B, N, H, W, 3).
        invd_i: crop inverse depth (B, H, W), 0 where missing.
        tgt_i2r, w_i2r: image->render targets and weights, (B, N, H, W, 3).
        iters: Gauss-Newton steps (training 3, inference 10).
        lm, ep: Levenberg-Marquardt (relative) and constant damping.
        depth_as_variable: RGB mode; crop inverse depths become Schur-eliminated unknowns.
        min_depth: points closer than this (metres) to either camera are ignored.
        depth_damping: optional (B, H, W) >= 0 with depth_as_variable: added to each crop
            pixel's damped depth-depth entry (the learned damping of the authors' RGB models);
            gradients flow to it.
        depth_ep: constant damping of the crop-depth unknowns (default: ``ep``); each one's damped
            depth-depth entry is ``Hdd (1 + lm) + depth_ep + depth_damping``.
        damp_before_schur: with depth_as_variable, the authors' order (their RGB solver): the pose
            block is damped (``H + lm diag(H) + ep I``) before the crop depths are eliminated, whose
            entries are then ``Hdd + depth_ep + depth_damping``. Only the torch twin implements it;
            the native backend falls back to the twin for this option.
        backend: "auto" | "native" | "torch".

    Pass ``None`` for both target and weight of a direction to leave it out. The options after
    the nine tensors are keyword-only.
    """
    return _solve(
        G0, Gr, K, invd_r, tgt_r2i, w_r2i, invd_i, tgt_i2r, w_i2r, iters=iters, lm=lm, ep=ep,
        depth_as_variable=depth_as_variable, min_depth=min_depth, depth_damping=depth_damping, depth_ep=depth_ep,
        damp_before_schur=damp_before_schur, backend=backend, scan=True,
    ).G


def bdpnp_unchecked(*args, **kwargs) -> BdpnpSolution:
    """:func:`bdpnp` without its full-tensor value scans; returns ``BdpnpSolution(G, ok)``.

    Same arguments and result ``G`` as :func:`bdpnp`. The shape, dtype and device checks
    stay (they read metadata only, and the native kernels check their buffers again); what
    is skipped is every check that reads the data: finite inputs, weights and depth damping
    >= 0, positive focal lengths. For callers whose inputs were checked once already, like
    the refinement loop's inner step. Non-finite or negative inputs then give an undefined
    (but memory-safe) result. ``ok`` (B, iters) bool is False where a step's damped system
    was not finite or not positive definite, which left the pose unchanged.
    """
    return _solve(*args, **kwargs, scan=False)


bdpnp_unchecked.__signature__ = inspect.signature(bdpnp).replace(return_annotation=BdpnpSolution)


# The defaults are bdpnp's (bdpnp passes every argument; bdpnp_unchecked callers may not).
def _solve(G0, Gr, K, invd_r, tgt_r2i, w_r2i, invd_i, tgt_i2r, w_i2r, *, iters=DEFAULT_ITERS, lm=DEFAULT_LM,
           ep=DEFAULT_EP, depth_as_variable=False, min_depth=DEFAULT_MIN_DEPTH, depth_damping=None, depth_ep=None,
           damp_before_schur=False, backend="auto", scan: bool) -> BdpnpSolution:
    """Checks the arguments (with the full-tensor scans when ``scan``) and solves."""
    op = "bdpnp"
    use_r2i = tgt_r2i is not None or w_r2i is not None
    use_i2r = tgt_i2r is not None or w_i2r is not None
    if not (use_r2i or use_i2r):
        raise ValueError(f"{op}: give targets and weights for at least one direction")
    check_tensor(op, "G0", G0, (None, 4, 4), ("B", "4", "4"))
    B = G0.shape[0]
    check_tensor(op, "Gr", Gr, (B, None, 4, 4), ("B", "N", "4", "4"))
    N = Gr.shape[1]
    check_tensor(op, "K", K, (B, 3, 3), ("B", "3", "3"))
    if use_r2i and (tgt_r2i is None or w_r2i is None or invd_r is None):
        raise ValueError(f"{op}: the render->image direction needs invd_r, tgt_r2i and w_r2i together")
    if use_i2r and (tgt_i2r is None or w_i2r is None or invd_i is None):
        raise ValueError(f"{op}: the image->render direction needs invd_i, tgt_i2r and w_i2r together")
    ref = invd_r if invd_r is not None else invd_i
    if ref is None:
        raise ValueError(f"{op}: need invd_r or invd_i")
    H, W = ref.shape[-2:]
    named = {"G0": G0, "Gr": Gr, "K": K}
    if invd_r is not None:
        named["invd_r"] = check_tensor(op, "invd_r", invd_r, (B, N, None, None), ("B", "N", "H", "W"))
        H, W = invd_r.shape[-2:]
    if invd_i is not None:
        named["invd_i"] = check_tensor(op, "invd_i", invd_i, (B, H, W), ("B", "H", "W"))
    for name, t, on in (("tgt_r2i", tgt_r2i, use_r2i), ("w_r2i", w_r2i, use_r2i),
                        ("tgt_i2r", tgt_i2r, use_i2r), ("w_i2r", w_i2r, use_i2r)):
        if on:
            named[name] = check_tensor(op, name, t, (B, N, H, W, 3), ("B", "N", "H", "W", "3"))
    check_same(op, named)
    use_native = resolve_backend(backend, op, list(named.values())) == "native"
    if scan:
        for name, t in named.items():
            check_finite(op, name, t)
        for name in ("w_r2i", "w_i2r"):
            if name in named and bool((named[name] < 0).any()):
                raise ValueError(f"{op}: {name} must be >= 0")
        if not bool(((K[:, 0, 0] > 0) & (K[:, 1, 1] > 0)).all()):
            raise ValueError(f"{op}: K must have positive focal lengths fx = K[:, 0, 0] and fy = K[:, 1, 1]")
    if not isinstance(iters, int) or iters < 0:
        raise ValueError(f"{op}: iters must be an int >= 0, got {iters!r}")
    if depth_ep is None:
        depth_ep = ep
    if not (lm >= 0 and ep >= 0 and depth_ep >= 0):  # also catches NaN
        raise ValueError(f"{op}: lm, ep and depth_ep must be >= 0, got lm={lm}, ep={ep}, depth_ep={depth_ep}")
    if depth_as_variable and not use_i2r:
        raise ValueError(f"{op}: depth_as_variable needs the image->render direction")
    if depth_damping is not None:
        if not depth_as_variable:
            raise ValueError(f"{op}: depth_damping is only used with depth_as_variable=True")
        check_tensor(op, "depth_damping", depth_damping, (B, H, W), ("B", "H", "W"))
        check_same(op, {"G0": G0, "depth_damping": depth_damping})
        if scan:
            check_finite(op, "depth_damping", depth_damping)
            if bool((depth_damping < 0).any()):
                raise ValueError(f"{op}: depth_damping must be >= 0")
    o = _Options(iters, float(lm), float(ep), float(depth_ep), float(min_depth), bool(depth_as_variable),
                 use_r2i, use_i2r, bool(damp_before_schur and depth_as_variable))
    if o.damp_before_schur:
        use_native = False  # the C++ solver has cir's order only: the torch twin runs this option
    if not use_native:
        return _bdpnp_torch(G0, Gr, K, invd_r, tgt_r2i, w_r2i, invd_i, tgt_i2r, w_i2r, depth_damping, o)
    given = {"G0": G0, "Gr": Gr, "K": K}
    if use_r2i:
        given.update(invd_r=invd_r, tgt_r2i=tgt_r2i, w_r2i=w_r2i)
    if use_i2r:
        given.update(invd_i=invd_i, tgt_i2r=tgt_i2r, w_i2r=w_i2r)
    if depth_damping is not None:
        given["depth_damping"] = depth_damping
    return BdpnpSolution(*_BdpnpNative.apply(o, tuple(given), *given.values()))
