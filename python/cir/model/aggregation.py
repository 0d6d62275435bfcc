"""The RGB-only aggregation head (the authors' ``agg``, "GraphAgg").

In RGB mode the crop's inverse depth is an unknown of BD-PnP. This head turns
the hidden states of the crop's image->render pairs into a per-pixel damping
(``eta`` >= 0) added to that unknown's normal equation: it averages the pairs
after a first convolution, so every render votes on how much to trust the
crop-depth update at each pixel.
"""
from __future__ import annotations

import torch
from torch import nn

from .clipping import GradientClip
from .conv import Conv2d

ETA_SCALE = 0.01  # the released models' output scale


class AggregationHead(nn.Module):
    """Hidden states (B, P, hidden, H, W) of one image's pairs -> damping (B, H, W) >= 0."""

    def __init__(self, hidden_dim: int = 128, dim: int = 128, grad_clip: float = 0.01) -> None:
        super().__init__()
        self.hidden_dim = hidden_dim
        self.conv1 = Conv2d(hidden_dim, dim, 3, padding=1)
        self.conv2 = Conv2d(dim, dim, 3, padding=1)
        self.relu = nn.ReLU()
        self.eta = nn.Sequential(Conv2d(dim, 1, 3, padding=1), GradientClip(grad_clip), nn.Softplus())

    def forward(self, net: torch.Tensor) -> torch.Tensor:
        if net.dim() != 5 or net.shape[2] != self.hidden_dim:
            raise ValueError(f"AggregationHead: net must be (B, P, {self.hidden_dim}, H, W), got {tuple(net.shape)}")
        B, P, C, H, W = net.shape
        x = self.relu(self.conv1(net.reshape(B * P, C, H, W)))
        x = x.view(B, P, -1, H, W).mean(dim=1)  # the mean over pairs: the same for any number of renders
        x = self.relu(self.conv2(x))
        return ETA_SCALE * self.eta(x)[:, 0]
