"""The CIR network: the module tree of the authors' ``RaftSe3``.

Top-level names ``fnet`` (feature encoder), ``cnet`` (context encoder),
``update`` (update operator) and, in RGB mode, ``agg`` (aggregation head) are
those of the released checkpoints; with the ``paper`` config every parameter
name and shape matches, so their state dicts load with ``strict=True``.
The loop around it lives in :class:`cir.model.estimator.NetworkEstimator`.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import nn

from .aggregation import AggregationHead
from .config import NetworkConfig
from .extractor import ContextEncoder, FeatureEncoder
from .update import UpdateBlock


class CIRNetwork(nn.Module):
    """Encoders, update operator and (RGB) aggregation head built from a :class:`NetworkConfig`."""

    def __init__(self, config: Optional[NetworkConfig] = None) -> None:
        super().__init__()
        config = NetworkConfig() if config is None else config
        if not isinstance(config, NetworkConfig):
            raise TypeError(f"CIRNetwork: config must be a NetworkConfig, got {type(config).__name__}")
        self.config = config
        c = config
        self.fnet = FeatureEncoder(out_dim=c.feature_dim, width=c.encoder_dim)
        self.cnet = ContextEncoder(hidden_dim=c.hidden_dim, context_dim=c.context_dim, width=c.encoder_dim)
        if c.rgb_only:
            self.agg = AggregationHead(hidden_dim=c.hidden_dim, dim=c.agg_dim, grad_clip=c.grad_clip)
        self.update = UpdateBlock(
            hidden_dim=c.hidden_dim,
            context_dim=c.context_dim,
            corr_planes=c.corr_planes,
            corr_hidden=c.corr_hidden,
            motion_hidden=c.motion_hidden,
            motion_dim=c.motion_dim,
            head_dim=c.head_dim,
            grad_clip=c.grad_clip,
        )

    @property
    def dtype(self) -> torch.dtype:
        return next(self.parameters()).dtype

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def features(self, images: torch.Tensor) -> torch.Tensor:
        """Matching features: images (..., 3, H, W) in [0, 1] -> (..., feature_dim, H/4, W/4)."""
        return self.fnet(images)

    def context(self, source: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Initial hidden state and context of (source, target) pairs, (..., 3, H, W) each."""
        return self.cnet.split(source, target)

    def aggregate(self, net: torch.Tensor) -> torch.Tensor:
        """RGB mode: crop-depth damping (B, H4, W4) from the image->render hidden states (B, N, C, H4, W4)."""
        if not self.config.rgb_only:
            raise RuntimeError("CIRNetwork.aggregate: this network has no aggregation head (config.rgb_only=False)")
        return self.agg(net)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def extra_repr(self) -> str:
        return f"rgb_only={self.config.rgb_only}, parameters={self.num_parameters():,}"
