"""Image encoders: a residual CNN to 1/4 resolution (RAFT's BasicEncoder).

The feature encoder (``fnet``) runs on the crop and on every render with
instance normalisation; its maps fill the correlation pyramids. The context
encoder (``cnet``) runs on each (source, target) pair stacked on channels,
without normalisation, and its output splits into the GRU's initial hidden
state (tanh) and the context features (ReLU) that stay fixed over the inner
loop. Module names follow the authors' code so their checkpoints load.
"""
from __future__ import annotations

import torch
from torch import nn

from .conv import Conv2d

NORMS = ("instance", "none")


def _norm(kind: str, channels: int) -> nn.Module:
    # affine-free instance norm has no parameters, so neither choice adds state-dict entries
    return nn.InstanceNorm2d(channels) if kind == "instance" else nn.Identity()


class ResidualBlock(nn.Module):
    """Two 3x3 convolutions with a (strided 1x1) shortcut."""

    def __init__(self, in_dim: int, out_dim: int, norm: str = "instance", stride: int = 1) -> None:
        super().__init__()
        self.conv1 = Conv2d(in_dim, out_dim, 3, padding=1, stride=stride)
        self.conv2 = Conv2d(out_dim, out_dim, 3, padding=1)
        self.norm1 = _norm(norm, out_dim)
        self.norm2 = _norm(norm, out_dim)
        self.relu = nn.ReLU(inplace=True)
        if stride == 1 and in_dim == out_dim:
            self.downsample = None
        else:
            self.downsample = nn.Sequential(Conv2d(in_dim, out_dim, 1, stride=stride), _norm(norm, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.norm1(self.conv1(x)))
        y = self.relu(self.norm2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return self.relu(x + y)


class Encoder(nn.Module):
    """(..., in_dim, H, W) -> (..., out_dim, ceil(H/4), ceil(W/4)).

    A 7x7 stem at full resolution, three stages of two residual blocks
    (``width``, 2 ``width``, 4 ``width`` channels; the last two halve the
    resolution) and a 1x1 output projection.
    """

    def __init__(self, in_dim: int = 3, out_dim: int = 128, width: int = 32, norm: str = "instance") -> None:
        super().__init__()
        if norm not in NORMS:
            raise ValueError(f"Encoder: norm must be one of {NORMS}, got {norm!r}")
        self.in_dim, self.out_dim = in_dim, out_dim
        self.conv1 = Conv2d(in_dim, width, 7, padding=3)
        self.norm1 = _norm(norm, width)
        self.relu1 = nn.ReLU(inplace=True)
        self.layer1 = self._stage(width, width, norm, stride=1)
        self.layer2 = self._stage(width, 2 * width, norm, stride=2)
        self.layer3 = self._stage(2 * width, 4 * width, norm, stride=2)
        self.conv2 = Conv2d(4 * width, out_dim, 1)
        for m in self.modules():  # the authors' initialisation, for training from scratch
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    @staticmethod
    def _stage(in_dim: int, out_dim: int, norm: str, stride: int) -> nn.Sequential:
        return nn.Sequential(ResidualBlock(in_dim, out_dim, norm, stride), ResidualBlock(out_dim, out_dim, norm, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() < 4 or x.shape[-3] != self.in_dim:
            raise ValueError(f"Encoder: input must be (..., {self.in_dim}, H, W), got {tuple(x.shape)}")
        lead = x.shape[:-3]
        x = x.reshape(-1, *x.shape[-3:])
        x = self.relu1(self.norm1(self.conv1(x)))
        x = self.layer3(self.layer2(self.layer1(x)))
        x = self.conv2(x)
        return x.view(*lead, *x.shape[1:])


class FeatureEncoder(Encoder):
    """Matching features of images (..., 3, H, W), instance-normalised."""

    def __init__(self, out_dim: int = 128, width: int = 32) -> None:
        super().__init__(in_dim=3, out_dim=out_dim, width=width, norm="instance")


class ContextEncoder(Encoder):
    """Hidden-state init and context of (source, target) image pairs, bidirectional as in the paper."""

    def __init__(self, hidden_dim: int = 128, context_dim: int = 128, width: int = 32) -> None:
        super().__init__(in_dim=6, out_dim=hidden_dim + context_dim, width=width, norm="none")
        self.hidden_dim, self.context_dim = hidden_dim, context_dim

    def split(self, source: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """source, target (..., 3, H, W) -> hidden (tanh) and context (ReLU), (..., C, H/4, W/4) each."""
        if source.shape != target.shape:
            raise ValueError(
                f"ContextEncoder: source and target must have the same shape, got {tuple(source.shape)} "
                f"and {tuple(target.shape)}"
            )
        out = self(torch.cat([source, target], dim=-3))
        hidden, context = out.split([self.hidden_dim, self.context_dim], dim=-3)
        return torch.tanh(hidden), torch.relu(context)
