"""The update operator: encoders of the GRU's inputs, the ConvGRU and its two heads.

Per image pair and direction, one step takes the correlation features at the
induced correspondences, the solver residual of the previous step (target -
induced, 3 channels: u, v, inverse depth) and the depth residual (sampled
target inverse depth - induced inverse depth), updates the hidden state and
reads out revisions (u, v, inverse depth) and confidence-weight logits.
Clipping layers bound the gradients that reach the inputs and the heads.
"""
from __future__ import annotations

import torch
from torch import nn

from .clipping import GradientClip


def _input_encoder(in_dim: int, hidden: int, out_dim: int, kernel: int, clip: float) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_dim, hidden, kernel, padding=kernel // 2),
        nn.ReLU(),
        nn.Conv2d(hidden, out_dim, 3, padding=1),
        GradientClip(clip),
        nn.ReLU(),
    )


def _head(in_dim: int, hidden: int, clip: float) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_dim, hidden, 3, padding=1),
        nn.ReLU(),
        nn.Conv2d(hidden, 3, 3, padding=1),
        GradientClip(clip),
    )


class ConvGRU(nn.Module):
    """Convolutional GRU with 3x3 gates over the hidden state and the concatenated inputs."""

    def __init__(self, hidden_dim: int, input_dim: int) -> None:
        super().__init__()
        self.hidden_dim, self.input_dim = hidden_dim, input_dim
        self.convz = nn.Conv2d(hidden_dim + input_dim, hidden_dim, 3, padding=1)
        self.convr = nn.Conv2d(hidden_dim + input_dim, hidden_dim, 3, padding=1)
        self.convq = nn.Conv2d(hidden_dim + input_dim, hidden_dim, 3, padding=1)

    def forward(self, h: torch.Tensor, *inputs: torch.Tensor) -> torch.Tensor:
        x = torch.cat(inputs, dim=1)
        hx = torch.cat([h, x], dim=1)
        z = torch.sigmoid(self.convz(hx))
        r = torch.sigmoid(self.convr(hx))
        q = torch.tanh(self.convq(torch.cat([r * h, x], dim=1)))
        return (1 - z) * h + z * q


class UpdateBlock(nn.Module):
    """One GRU step over P = (objects x pairs x directions) maps of H4 x W4.

    ``flow_encoder`` encodes the 3-channel solver residual (the authors' name),
    ``dz_encoder`` the depth residual.
    """

    def __init__(
        self,
        hidden_dim: int = 128,
        context_dim: int = 128,
        corr_planes: int = 196,
        corr_hidden: int = 128,
        motion_hidden: int = 128,
        motion_dim: int = 64,
        head_dim: int = 128,
        grad_clip: float = 0.01,
    ) -> None:
        super().__init__()
        self.hidden_dim, self.context_dim, self.corr_planes = hidden_dim, context_dim, corr_planes
        self.corr_encoder = nn.Sequential(
            nn.Conv2d(corr_planes, corr_hidden, 1),
            nn.ReLU(),
            nn.Conv2d(corr_hidden, corr_hidden, 3, padding=1),
            GradientClip(grad_clip),
            nn.ReLU(),
        )
        self.flow_encoder = _input_encoder(3, motion_hidden, motion_dim, 7, grad_clip)
        self.dz_encoder = _input_encoder(1, motion_hidden, motion_dim, 7, grad_clip)
        self.weight = _head(hidden_dim, head_dim, grad_clip)
        self.delta = _head(hidden_dim, head_dim, grad_clip)
        self.gru = ConvGRU(hidden_dim, context_dim + corr_hidden + 2 * motion_dim)

    def forward(
        self, net: torch.Tensor, inp: torch.Tensor, corr: torch.Tensor, resid: torch.Tensor, dz: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """net (P, hidden, H, W), inp (P, context, H, W), corr (P, corr_planes, H, W),
        resid (P, 3, H, W), dz (P, 1, H, W) -> new net, revisions (P, 3, H, W), weight logits (P, 3, H, W)."""
        expected = {"net": self.hidden_dim, "inp": self.context_dim, "corr": self.corr_planes, "resid": 3, "dz": 1}
        tensors = {"net": net, "inp": inp, "corr": corr, "resid": resid, "dz": dz}
        for name, t in tensors.items():
            if t.dim() != 4 or t.shape[1] != expected[name] or t.shape[0] != net.shape[0] or t.shape[2:] != net.shape[2:]:
                raise ValueError(
                    f"UpdateBlock: {name} must be (P, {expected[name]}, H, W) with P, H, W of net "
                    f"{tuple(net.shape)}, got {tuple(t.shape)}"
                )
        net = self.gru(net, inp, self.corr_encoder(corr), self.flow_encoder(resid), self.dz_encoder(dz))
        return net, self.delta(net), self.weight(net)
