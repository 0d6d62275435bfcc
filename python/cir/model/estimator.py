"""The learned correspondence estimator: the CIR network behind the loop's seam.

``begin`` runs once per outer iteration: features of the crop and of every
render, one correlation pyramid over all (source, target) pairs of both
directions, the context encoder's hidden state and context, and the
context's share of the GRU gates (fixed over the inner loop). ``revise``
runs once per inner iteration: correlation lookup at the induced
correspondences, depth residuals, the previous solver residuals, a GRU step,
and revised targets with masked confidence weights for BD-PnP.

Pairs are ordered as in the authors' code: for each object, first the N
render->image pairs (source render k, target crop), then the N image->render
pairs (source crop, target render k).
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from typing import Any, Optional, Union

import torch

from ..correspondence import PairBatch, Revision
from ..ops import CorrPyramid, bilinear_sample
from .config import NetworkConfig
from .conv import bfloat16_native, reduced_precision, winograd, winograd_available, winograd_usable
from .conventions import Conventions, conventions_of
from .network import CIRNetwork

CORR_MODES = ("auto", "all_pairs", "on_the_fly")
AUTO_VOLUME_BYTES = 2 << 30  # "auto" builds the all-pairs volume up to this size, else looks up on the fly
MISSING_INVD = 1e3  # inverse depth read where a target has no depth: the released models saw 1 / 1e-3 there
DZ_LIMIT = 1.0  # depth residuals are clamped to +-1 before the GRU
# The aggregation head's damping is in the authors' weight units: their solver
# scales the confidence weights by 1e-3 and bdpnp does not, so it enters the
# crop-depth normal equation 1e3 times larger. Unscaled (about 0.007 at
# initialisation, against depth-depth entries of tens to hundreds) it could
# hardly act.
DEPTH_DAMPING_SCALE = 1e3
# NetworkEstimator.precision -> (the feature encoder's convolution precision, every other's): "mixed"
# keeps the features the correlation volume is built from in float32, where bfloat16 cost recall
PRECISION_MODES = {"float32": ("float32", "float32"), "bfloat16": ("bfloat16", "bfloat16"),
                   "mixed": ("float32", "bfloat16")}
PRECISION_CHOICES = (*PRECISION_MODES, "auto")


@dataclass
class NetworkState:
    """Everything ``revise`` needs between inner iterations of one outer iteration."""

    pairs: PairBatch
    batch: int
    renders: int
    corr: CorrPyramid  # over B * 2N pairs
    net: torch.Tensor  # (B * 2N, hidden, H4, W4), updated each step
    inp: torch.Tensor  # (B * 2N, context, H4, W4), fixed
    gates: torch.Tensor  # (B * 2N, 3 hidden, H4, W4): the context's share of the GRU gates, fixed
    src_valid: torch.Tensor  # (B, 2N, H4, W4) source pixel has depth and lies on the object
    tgt_invd: torch.Tensor  # (B * 2N, 1, H4, W4) target inverse depth, missing filled with MISSING_INVD
    tgt_mask: torch.Tensor  # (B * 2N, 1, H4, W4) float target mask
    depth_planes: Optional[torch.Tensor] = None  # RGB mode: (B * 2N, 2, H4, W4) source and target depth
    prev_target: Optional[torch.Tensor] = None  # (B, 2N, H4, W4, 3) revised targets of the previous step
    # the authors' conventions only: per-pair source masks and depths, the full-resolution target masks
    src_mask: Optional[torch.Tensor] = None  # (B, 2N, H4, W4) bool
    invd_src: Optional[torch.Tensor] = None  # (B, 2N, H4, W4)
    invd_tgt: Optional[torch.Tensor] = None  # (B, 2N, H4, W4)
    tgt_mask_full: Optional[torch.Tensor] = None  # (B * 2N, 1, Hc, Wc) float
    step: int = 0
    extras: dict[str, Any] = field(default_factory=dict)


def _check(name: str, t: Any, shape: tuple, what: str) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"NetworkEstimator: {name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
        raise ValueError(f"NetworkEstimator: {name} must be {what}, got {tuple(t.shape)}")


def _both(render: torch.Tensor, crop: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(source, target) stacks over the 2N pairs from per-render (B, N, ...) and crop (B, ...) tensors."""
    crop_n = crop[:, None].expand(crop.shape[0], n, *crop.shape[1:])
    return torch.cat([render, crop_n], dim=1), torch.cat([crop_n, render], dim=1)


class NetworkEstimator:
    """A :class:`~cir.correspondence.CorrespondenceEstimator` driven by a :class:`CIRNetwork`.

    Args:
        network: the network; its parameters' dtype and device are used for all its inputs.
        backend: ``"auto" | "native" | "torch"`` for the correlation lookup and bilinear sampling.
        corr_mode: ``"all_pairs"`` (one volume per pair, fastest lookups), ``"on_the_fly"``
            (no volume, flat memory) or ``"auto"`` (all pairs while the volume and its pooled levels
            stay under 2 GiB: one object of the paper config with 7 renders takes 1.7 GB in float32).
        channels_last: run the convolutions on channels-last tensors (the network's weights are
            converted on first use). None (default): at inference on the CPU, where it is about 1.4x
            faster (benchmarks/bench_model.py), unless ``winograd`` is on (NNPACK convolves
            channels-first); the results differ from channels-first in float rounding only.
        winograd: run the 3x3 convolutions through NNPACK's Winograd transform (see
            :mod:`cir.model.conv`). None (default): at inference on the CPU in float32 where this
            torch build has NNPACK, about 0.76x the time of a revise (benchmarks/bench_conv.py);
            the results differ from the direct convolution's in float32 rounding only. Never
            where gradients are recorded, and not after ``torch.set_num_threads`` changed the
            thread count NNPACK's pool started with (then channels-last oneDNN, as with False).
        precision: ``"float32"`` (default), ``"bfloat16"``, ``"mixed"`` or ``"auto"``. bfloat16:
            inference convolutions on bfloat16 copies of their inputs and weights, through
            channels-last oneDNN (NNPACK off), about half the convolutions' time on CPUs with
            bfloat16 instructions (:func:`cir.model.conv.bfloat16_native`; elsewhere emulated and
            slower); see :func:`cir.model.conv.reduced_precision`. ``"mixed"``: the same, but the
            feature encoder (whose features the correlation volume is built from) stays float32.
            ``"auto"``: mixed where this CPU has those instructions, else float32. Training and
            recorded gradients always run in the network's dtype.
    """

    @property
    def thread_safe(self) -> bool:
        """Whether the loop may refine objects in threads (``RefineConfig.parallel_batches``): begin and
        revise keep no state here, but NNPACK's single thread pool would serialise the threads (and
        round unlike a one-thread run), so not where NNPACK runs."""
        if self.winograd is None:
            return not (self._float32_cpu_inference() and winograd_available() and self._precision() == "float32")
        return not self.winograd

    def __init__(self, network: CIRNetwork, backend: str = "auto", corr_mode: str = "auto",
                 channels_last: bool | None = None, winograd: bool | None = None,
                 precision: str = "float32") -> None:
        if not isinstance(network, CIRNetwork):
            raise TypeError(f"NetworkEstimator: network must be a CIRNetwork, got {type(network).__name__}")
        if backend not in ("auto", "native", "torch"):
            raise ValueError(f"NetworkEstimator: backend must be 'auto', 'native' or 'torch', got {backend!r}")
        if corr_mode not in CORR_MODES:
            raise ValueError(f"NetworkEstimator: corr_mode must be one of {CORR_MODES}, got {corr_mode!r}")
        if channels_last not in (None, True, False):
            raise ValueError(f"NetworkEstimator: channels_last must be None, True or False, got {channels_last!r}")
        if winograd not in (None, True, False):
            raise ValueError(f"NetworkEstimator: winograd must be None, True or False, got {winograd!r}")
        check_precision(precision)
        self.network, self.backend, self.corr_mode = network, backend, corr_mode
        self.channels_last, self.winograd, self.precision = channels_last, winograd, precision
        self.conventions: Conventions = conventions_of(network.config)

    def _inference_on_cpu(self) -> bool:
        return self.network.device.type == "cpu" and not (torch.is_grad_enabled() and self.network.training)

    def _winograd(self) -> bool:
        """Whether this call's 3x3 convolutions go through NNPACK (see ``winograd``)."""
        if self.winograd is None:
            return self._float32_cpu_inference() and winograd_usable() and self._precision() == "float32"
        return self.winograd

    def _float32_cpu_inference(self) -> bool:
        return self._inference_on_cpu() and self.network.dtype == torch.float32

    def _precision(self) -> str:
        """This call's convolution precision: ``precision`` at CPU inference in float32, else float32."""
        check_precision(self.precision)
        if not self._float32_cpu_inference():
            return "float32"
        if self.precision == "auto":
            return "mixed" if bfloat16_native() else "float32"
        return self.precision

    def _modes(self) -> contextlib.ExitStack:
        """The convolution modes of one begin or revise: NNPACK and reduced precision (the feature
        encoder's is set apart in ``_begin``)."""
        stack = contextlib.ExitStack()
        stack.enter_context(winograd(self._winograd()))
        stack.enter_context(reduced_precision(PRECISION_MODES[self._precision()][1]))
        return stack

    def _layout(self, device: torch.device) -> torch.memory_format:
        """The update block's memory format in this call (see ``channels_last`` and ``winograd``).

        Converts the weights of the context encoder and the update block to match: the update
        block stays channels-first under NNPACK, which takes channels-first input only (a
        channels-last input falls back to oneDNN, which is what the context encoder's 16-channel
        full-resolution maps want). The feature encoder's instance norms are slower channels-last.
        """
        use = self.channels_last
        if use is None:
            use = self._inference_on_cpu()
        cnet_format = torch.channels_last if use else torch.contiguous_format
        update_format = torch.contiguous_format if self._winograd() and self.channels_last is None else cnet_format
        for part, fmt in ((self.network.cnet, cnet_format), (self.network.update, update_format)):
            w = next(m.weight for m in part.modules() if isinstance(m, torch.nn.Conv2d))
            if not w.is_contiguous(memory_format=fmt):
                part.to(memory_format=fmt)
        return update_format

    @classmethod
    def from_checkpoint(
        cls,
        path: Any,
        config: Optional[NetworkConfig] = None,
        backend: str = "auto",
        corr_mode: str = "auto",
        map_location: Union[str, torch.device] = "cpu",
        precision: str = "float32",
    ) -> "NetworkEstimator":
        """Load a cir checkpoint or an authors' ``.pth`` (see :func:`cir.model.checkpoint.load_network`)."""
        from .checkpoint import load_network

        check_precision(precision)
        network = load_network(path, config=config, map_location=map_location).eval()
        return cls(network, backend=backend, corr_mode=corr_mode, precision=precision)

    def solver_settings(self, rgb_only: bool) -> dict:
        """BD-PnP damping matching the authors' solvers, which the released weights were trained with.

        Both scale the confidence weights by 1e-3; cir's bdpnp does not, so their constants
        grow by 1e3 here. RGB-D: ep=10, lm=1e-5 on ``H + ep I + lm diag(H)``, i.e. lm=1e-5,
        ep=1e4. RGB: the pose block ep=0.1, lm=1e-4 (ep=100 here); the crop-depth unknowns
        1e-7 plus the learned damping (depth_ep=1e-4 here; the head's output is scaled to
        match, see DEPTH_DAMPING_SCALE).

        With the authors' conventions also their 0.2 m depth limit and, RGB, their damping order
        (the pose block damped before the Schur complement).
        """
        authors = self.conventions.name == "authors"
        extra = {"min_depth": self.conventions.min_depth} if authors else {}
        if rgb_only:
            if self.conventions.damp_before_schur:
                extra["damp_before_schur"] = True
            return {"lm": 1e-4, "ep": 100.0, "depth_ep": 1e-4, **extra}
        return {"lm": 1e-5, "ep": 1e4, **extra}

    @property
    def config(self) -> NetworkConfig:
        return self.network.config

    # ------------------------------------------------------------------ begin

    def _validate_pairs(self, pairs: PairBatch) -> tuple[int, int, int, int]:
        if not isinstance(pairs, PairBatch):
            raise TypeError(f"NetworkEstimator.begin: pairs must be a PairBatch, got {type(pairs).__name__}")
        _check("pairs.crop_rgb", pairs.crop_rgb, (None, 3, None, None), "(B, 3, Hc, Wc)")
        B, _, Hc, Wc = pairs.crop_rgb.shape
        _check("pairs.render_rgb", pairs.render_rgb, (B, None, 3, Hc, Wc), f"(B={B}, N, 3, {Hc}, {Wc})")
        N = pairs.render_rgb.shape[1]
        if N < 1:
            raise ValueError("NetworkEstimator.begin: pairs.render_rgb must hold at least one render (N >= 1)")
        if Hc % 4 or Wc % 4:
            raise ValueError(f"NetworkEstimator.begin: crop size must be a multiple of 4, got {Hc}x{Wc}")
        H, W = Hc // 4, Wc // 4
        _check("pairs.crop_invd", pairs.crop_invd, (B, H, W), f"(B={B}, H4={H}, W4={W})")
        _check("pairs.crop_mask", pairs.crop_mask, (B, H, W), f"(B={B}, H4={H}, W4={W})")
        _check("pairs.render_invd", pairs.render_invd, (B, N, H, W), f"(B={B}, N={N}, H4={H}, W4={W})")
        _check("pairs.render_mask", pairs.render_mask, (B, N, H, W), f"(B={B}, N={N}, H4={H}, W4={W})")
        _check("pairs.Gr", pairs.Gr, (B, N, 4, 4), f"(B={B}, N={N}, 4, 4)")
        for name in ("crop_rgb", "render_rgb", "crop_invd", "render_invd"):
            t = getattr(pairs, name)
            if not t.is_floating_point():
                raise TypeError(f"NetworkEstimator.begin: pairs.{name} must be floating point, got {t.dtype}")
            if not torch.isfinite(t).all():
                raise ValueError(f"NetworkEstimator.begin: pairs.{name} has NaN or infinite values")
        if (pairs.crop_invd < 0).any() or (pairs.render_invd < 0).any():
            raise ValueError("NetworkEstimator.begin: inverse depths must be >= 0 (0 = missing)")
        if pairs.rgb_only != self.config.rgb_only:
            raise ValueError(
                f"NetworkEstimator.begin: pairs.rgb_only={pairs.rgb_only} but the network was built with "
                f"config.rgb_only={self.config.rgb_only}; use the matching (RGB or RGB-D) model"
            )
        return B, N, H, W

    def _corr_mode(self, P: int, H: int, W: int, dtype: torch.dtype) -> str:
        if self.corr_mode != "auto":
            return self.corr_mode
        levels = sum(4.0**-l for l in range(self.config.corr_levels))  # the pooled levels add up to ~1/3 more
        volume = P * (H * W) ** 2 * levels * torch.finfo(dtype).bits / 8
        return "all_pairs" if volume <= AUTO_VOLUME_BYTES else "on_the_fly"

    def _grad(self) -> torch.autograd.grad_mode.set_grad_enabled:
        # an eval-mode network never records graphs: 40 inner steps of hidden-state history
        # would otherwise pile up when the loop forgets torch.no_grad()
        return torch.set_grad_enabled(torch.is_grad_enabled() and self.network.training)

    def begin(self, pairs: PairBatch) -> NetworkState:
        """Features, correlation pyramids (both directions) and context for one outer iteration.

        Gradients are recorded only when the network is in training mode (and grad is enabled).
        """
        with self._grad(), self._modes():
            return self._begin(pairs)

    def _begin(self, pairs: PairBatch) -> NetworkState:
        B, N, H, W = self._validate_pairs(pairs)
        Hc, Wc = pairs.crop_rgb.shape[-2:]
        c, net_ = self.config, self.network
        dtype, device = net_.dtype, net_.device
        P = B * 2 * N

        layout = self._layout(device)
        crop_rgb = pairs.crop_rgb.to(device, dtype)
        render_rgb = pairs.render_rgb.to(device, dtype)
        with reduced_precision(PRECISION_MODES[self._precision()][0]):
            fmaps = net_.features(torch.cat([render_rgb, crop_rgb[:, None]], dim=1))  # (B, N+1, F, H, W)
        if fmaps.shape[-2:] != (H, W):
            raise ValueError(f"NetworkEstimator.begin: features are {tuple(fmaps.shape[-2:])}, expected {(H, W)}")
        f_src, f_tgt = _both(fmaps[:, :N], fmaps[:, N], N)
        mode = self._corr_mode(P, H, W, dtype)
        corr = CorrPyramid(
            f_src.reshape(P, -1, H, W), f_tgt.reshape(P, -1, H, W),
            num_levels=c.corr_levels, radius=c.corr_radius, mode=mode, backend=self.backend,
        )

        img_src, img_tgt = _both(render_rgb, crop_rgb, N)
        net, inp = net_.context(img_src, img_tgt)  # (B, 2N, C, H, W)

        crop_invd = pairs.crop_invd.to(device, dtype)
        render_invd = pairs.render_invd.to(device, dtype)
        invd_src, invd_tgt = _both(render_invd, crop_invd, N)
        mask_src, mask_tgt = _both(pairs.render_mask.to(device).bool(), pairs.crop_mask.to(device).bool(), N)
        depth_planes = _depth_planes(invd_src, invd_tgt) if c.rgb_only else None
        authors = {}
        if self.conventions.fullres_masks:
            def full(m, shape):
                return torch.ones(shape, dtype=torch.bool, device=device) if m is None else m.to(device).bool()
            crop_full = full(pairs.crop_mask_full, (B, Hc, Wc))
            render_full = full(pairs.render_mask_full, (B, N, Hc, Wc))
            if crop_full.shape != (B, Hc, Wc) or render_full.shape != (B, N, Hc, Wc):
                raise ValueError(
                    f"NetworkEstimator.begin: full-resolution masks must be (B, Hc, Wc) and (B, N, Hc, Wc), got "
                    f"{tuple(crop_full.shape)} and {tuple(render_full.shape)}")
            _, tgt_full = _both(render_full, crop_full, N)
            authors = dict(src_mask=mask_src, invd_src=invd_src, invd_tgt=invd_tgt,
                           tgt_mask_full=tgt_full.to(dtype).reshape(P, 1, Hc, Wc))
        inp = inp.reshape(P, -1, H, W).contiguous(memory_format=layout)
        return NetworkState(
            pairs=pairs,
            batch=B,
            renders=N,
            corr=corr,
            net=net.reshape(P, -1, H, W).contiguous(memory_format=layout),
            inp=inp,
            gates=net_.update.context_gates(inp).contiguous(memory_format=layout),
            src_valid=mask_src & (invd_src > 0),
            tgt_invd=torch.where(invd_tgt > 0, invd_tgt, torch.full_like(invd_tgt, MISSING_INVD)).reshape(P, 1, H, W),
            tgt_mask=mask_tgt.to(dtype).reshape(P, 1, H, W),
            depth_planes=depth_planes,
            extras={"corr_mode": mode},
            **authors,
        )

    def set_crop_depth(self, state: NetworkState, crop_invd: torch.Tensor) -> None:
        """RGB, authors' conventions: the crop depth re-rendered at the new pose becomes the state.

        It feeds the next revisions' depth planes, the render->image target inverse depth and the
        validity of the crop's pixels (their ``depths[:, -1]``). Other conventions keep ``begin``'s.
        """
        if not self.conventions.image_depth_state or state.invd_src is None:
            return
        B, N = state.batch, state.renders
        H, W = state.tgt_mask.shape[-2:]
        _check("crop_invd", crop_invd, (B, H, W), f"(B={B}, H4={H}, W4={W})")
        crop = crop_invd.to(self.network.device, self.network.dtype)
        invd_src, invd_tgt = state.invd_src.clone(), state.invd_tgt.clone()
        invd_src[:, N:] = crop[:, None]
        invd_tgt[:, :N] = crop[:, None]
        state.invd_src, state.invd_tgt = invd_src, invd_tgt
        P = B * 2 * N
        state.tgt_invd = torch.where(invd_tgt > 0, invd_tgt, torch.full_like(invd_tgt, MISSING_INVD)).reshape(P, 1, H, W)
        if state.depth_planes is not None:
            state.depth_planes = _depth_planes(invd_src, invd_tgt)

    # ----------------------------------------------------------------- revise

    def _authors_keep(self, state: NetworkState, induced_r2i: torch.Tensor, induced_i2r: torch.Tensor,
                      target: torch.Tensor) -> torch.Tensor:
        """The authors' weight mask (B, 2N, H4, W4): the source lies on its mask with depth and
        projection both beyond ``min_depth`` at the current pose, and the target's full-resolution
        mask, bilinearly sampled at stride x the target, strictly inside that image."""
        B, N = state.batch, state.renders
        H, W = state.tgt_mask.shape[-2:]
        Hc, Wc = state.tgt_mask_full.shape[-2:]
        P = B * 2 * N
        md = self.conventions.min_depth
        zmax = 1.0 / md if md > 0 else float("inf")  # Z > min_depth <=> inverse depth < 1 / min_depth
        induced_d = torch.cat([induced_r2i[..., 2], induced_i2r[..., 2]], dim=1).to(target.device)
        src_ok = state.src_mask & (state.invd_src > 0) & (state.invd_src < zmax) & (induced_d < zmax)
        xy = target[..., :2] * float(Wc // W)  # the grid's stride
        inside = (xy[..., 0] > 0) & (xy[..., 1] > 0) & (xy[..., 0] < Wc - 1) & (xy[..., 1] < Hc - 1)
        on_mask = bilinear_sample(state.tgt_mask_full, xy.reshape(P, H, W, 2), backend=self.backend)
        return (src_ok & inside).to(target.dtype) * on_mask.view(B, 2 * N, H, W)


    def revise(
        self, state: NetworkState, G: torch.Tensor, induced_r2i: torch.Tensor, induced_i2r: torch.Tensor
    ) -> Revision:
        """One GRU step: revised targets (induced + revision) and masked sigmoid weights, both directions.

        ``Revision.extras`` holds ``confidence_r2i`` / ``confidence_i2r`` (B, N, H4, W4): the mean
        masked (u, v) weight, for heat maps; in RGB mode also ``depth_damping`` (B, H4, W4) from
        the aggregation head.
        """
        with self._grad(), self._modes():
            return self._revise(state, G, induced_r2i, induced_i2r)

    def _revise(
        self, state: NetworkState, G: torch.Tensor, induced_r2i: torch.Tensor, induced_i2r: torch.Tensor
    ) -> Revision:
        if not isinstance(state, NetworkState):
            raise TypeError(f"NetworkEstimator.revise: state must come from begin(), got {type(state).__name__}")
        B, N = state.batch, state.renders
        H, W = state.tgt_mask.shape[-2:]
        _check("G", G, (B, 4, 4), f"(B={B}, 4, 4)")
        _check("induced_r2i", induced_r2i, (B, N, H, W, 3), f"(B={B}, N={N}, H4={H}, W4={W}, 3)")
        _check("induced_i2r", induced_i2r, (B, N, H, W, 3), f"(B={B}, N={N}, H4={H}, W4={W}, 3)")
        if induced_r2i.dtype != induced_i2r.dtype:
            raise TypeError(
                f"NetworkEstimator.revise: induced_r2i and induced_i2r dtypes differ "
                f"({induced_r2i.dtype} vs {induced_i2r.dtype})"
            )
        out_dtype, out_device = induced_r2i.dtype, induced_r2i.device  # the solver's side (a GPU network: the CPU)
        dtype, device = self.network.dtype, self.network.device
        P = B * 2 * N

        # the solver's linearisation point is not learned through (as in the released code)
        coords = torch.cat([induced_r2i, induced_i2r], dim=1).detach().to(device, dtype)  # (B, 2N, H, W, 3)
        finite = torch.isfinite(coords).all(dim=-1)
        coords = torch.where(finite[..., None], coords, torch.zeros_like(coords))
        xy = coords[..., :2].reshape(P, H, W, 2)

        corr = state.corr(xy)
        if state.depth_planes is not None:
            corr = torch.cat([corr, state.depth_planes], dim=1)
        zinv = bilinear_sample(state.tgt_invd, xy, backend=self.backend)  # (P, 1, H, W)
        dz = (zinv[:, 0] - coords[..., 2].reshape(P, H, W)).clamp(-DZ_LIMIT, DZ_LIMIT)[:, None]
        if state.prev_target is None:
            resid = torch.zeros_like(coords)
        else:
            resid = state.prev_target - coords
        resid = resid.reshape(P, H, W, 3)
        # the authors' flow encoder reads the (H, W, 3) memory as (3, H, W): a reshape, no permute
        resid = resid.reshape(P, 3, H, W) if self.conventions.raw_residual else resid.permute(0, 3, 1, 2)

        layout = self._layout(device)
        corr, resid, dz = (t.contiguous(memory_format=layout) for t in (corr, resid, dz))
        net, delta, logits = self.network.update.step(state.net.contiguous(memory_format=layout),
                                                      state.gates.contiguous(memory_format=layout), corr, resid, dz)
        delta = delta.permute(0, 2, 3, 1).reshape(B, 2 * N, H, W, 3)
        logits = logits.permute(0, 2, 3, 1).reshape(B, 2 * N, H, W, 3)

        target = coords + delta
        # weights vanish where the source has no valid depth / object, and where the target
        # lands off the image or off the target's object mask
        if self.conventions.fullres_masks:
            keep = self._authors_keep(state, induced_r2i, induced_i2r, target)
        else:
            tx, ty = target[..., 0], target[..., 1]
            inside = (tx > 0) & (ty > 0) & (tx < W - 1) & (ty < H - 1)
            on_mask = bilinear_sample(state.tgt_mask, target[..., :2].reshape(P, H, W, 2), backend=self.backend)
            keep = (state.src_valid & finite & inside).to(dtype) * on_mask.view(B, 2 * N, H, W)
        weight = torch.sigmoid(logits) * keep[..., None]
        if self.config.rgb_only:
            # the released RGB solver fits (u, v) only; the crop depth is a variable there
            weight = weight * weight.new_tensor([1.0, 1.0, 0.0])

        state.net = net
        state.prev_target = target.detach()
        state.step += 1

        confidence = weight[..., :2].mean(dim=-1).detach().to(out_device, out_dtype)
        extras: dict[str, Any] = {
            "confidence_r2i": confidence[:, :N],
            "confidence_i2r": confidence[:, N:],
            "step": state.step,
        }
        if self.config.rgb_only:
            net5 = net.view(B, 2 * N, -1, H, W)
            damping = DEPTH_DAMPING_SCALE * self.network.aggregate(net5[:, N:])
            extras["depth_damping"] = damping.to(out_device, out_dtype)
        target, weight = target.to(out_device, out_dtype), weight.to(out_device, out_dtype)
        return Revision(
            tgt_r2i=target[:, :N], w_r2i=weight[:, :N], tgt_i2r=target[:, N:], w_i2r=weight[:, N:], extras=extras
        )


def check_precision(precision: Any, owner: str = "NetworkEstimator") -> None:
    """ValueError naming ``owner`` unless ``precision`` is one of PRECISION_CHOICES."""
    if precision not in PRECISION_CHOICES:
        raise ValueError(f"{owner}: precision must be one of {list(PRECISION_CHOICES)}, got {precision!r}")


def _depth_planes(invd_src: torch.Tensor, invd_tgt: torch.Tensor) -> torch.Tensor:
    # the released RGB model also sees both depth maps (clamped at 1 mm) beside the correlation
    depth = lambda d: torch.where(d > 0, 1 / d.clamp(min=1e-12), torch.full_like(d, 1e-3))  # noqa: E731
    B, P2, H, W = invd_src.shape
    return torch.stack([depth(invd_src), depth(invd_tgt)], dim=2).reshape(B * P2, 2, H, W)
