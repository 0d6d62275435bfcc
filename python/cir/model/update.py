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
from .conv import Conv2d, conv2d


def _input_encoder(in_dim: int, hidden: int, out_dim: int, kernel: int, clip: float) -> nn.Sequential:
    return nn.Sequential(
        Conv2d(in_dim, hidden, kernel, padding=kernel // 2),
        nn.ReLU(),
        Conv2d(hidden, out_dim, 3, padding=1),
        GradientClip(clip),
        nn.ReLU(),
    )


def _head(in_dim: int, hidden: int, clip: float) -> nn.Sequential:
    return nn.Sequential(
        Conv2d(in_dim, hidden, 3, padding=1),
        nn.ReLU(),
        Conv2d(hidden, 3, 3, padding=1),
        GradientClip(clip),
    )


class ConvGRU(nn.Module):
    """Convolutional GRU with 3x3 gates over the hidden state and the concatenated inputs.

    The first input (the context) is fixed over an outer loop, and a convolution is linear in
    its input channels: :meth:`context_gates` computes the context's share of the three gates'
    pre-activations (with their biases) once, and :meth:`step` adds it to the share of the hidden
    state and of the inputs that change every step. ``forward`` is the two in one call.
    """

    def __init__(self, hidden_dim: int, input_dim: int, context_dim: int = 0) -> None:
        super().__init__()
        if not 0 <= context_dim <= input_dim:
            raise ValueError(f"ConvGRU: context_dim must be in [0, input_dim={input_dim}], got {context_dim}")
        self.hidden_dim, self.input_dim, self.context_dim = hidden_dim, input_dim, context_dim
        self.convz = Conv2d(hidden_dim + input_dim, hidden_dim, 3, padding=1)
        self.convr = Conv2d(hidden_dim + input_dim, hidden_dim, 3, padding=1)
        self.convq = Conv2d(hidden_dim + input_dim, hidden_dim, 3, padding=1)

    def _split(self, conv: nn.Conv2d) -> tuple[torch.Tensor, torch.Tensor]:
        # (context channels, the hidden state's and the per-step inputs' channels) of one gate's kernel
        h, c = self.hidden_dim, self.context_dim
        w = conv.weight
        return w[:, h:h + c], torch.cat([w[:, :h], w[:, h + c:]], dim=1)

    def context_gates(self, context: torch.Tensor) -> torch.Tensor:
        """(P, context_dim, H, W) -> (P, 3 hidden_dim, H, W): z, r, q pre-activations from the context and biases."""
        convs = (self.convz, self.convr, self.convq)
        if self.context_dim == 0:
            bias = torch.cat([c.bias for c in convs])
            return bias.view(1, -1, 1, 1).expand(context.shape[0], -1, *context.shape[2:])
        weight = torch.cat([self._split(c)[0] for c in convs])
        return conv2d(context, weight, torch.cat([c.bias for c in convs]), padding=1)

    def step(self, h: torch.Tensor, gates: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """One update from the hidden state, :meth:`context_gates`' output and the other inputs concatenated."""
        hd = self.hidden_dim
        wz, wr, wq = (self._split(c)[1] for c in (self.convz, self.convr, self.convq))
        zr = torch.sigmoid(conv2d(torch.cat([h, x], dim=1), torch.cat([wz, wr]), padding=1) + gates[:, :2 * hd])
        z, r = zr[:, :hd], zr[:, hd:]
        q = torch.tanh(conv2d(torch.cat([r * h, x], dim=1), wq, padding=1) + gates[:, 2 * hd:])
        return (1 - z) * h + z * q

    def forward(self, h: torch.Tensor, *inputs: torch.Tensor) -> torch.Tensor:
        x = torch.cat(inputs, dim=1)
        c = self.context_dim
        return self.step(h, self.context_gates(x[:, :c]), x[:, c:])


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
            Conv2d(corr_planes, corr_hidden, 1),
            nn.ReLU(),
            Conv2d(corr_hidden, corr_hidden, 3, padding=1),
            GradientClip(grad_clip),
            nn.ReLU(),
        )
        self.flow_encoder = _input_encoder(3, motion_hidden, motion_dim, 7, grad_clip)
        self.dz_encoder = _input_encoder(1, motion_hidden, motion_dim, 7, grad_clip)
        self.weight = _head(hidden_dim, head_dim, grad_clip)
        self.delta = _head(hidden_dim, head_dim, grad_clip)
        self.gru = ConvGRU(hidden_dim, context_dim + corr_hidden + 2 * motion_dim, context_dim=context_dim)

    def context_gates(self, inp: torch.Tensor) -> torch.Tensor:
        """The context's fixed share of the GRU gates, once per outer loop: (P, context, H, W) -> (P, 3 hidden, H, W)."""
        if inp.dim() != 4 or inp.shape[1] != self.context_dim:
            raise ValueError(f"UpdateBlock: inp must be (P, {self.context_dim}, H, W), got {tuple(inp.shape)}")
        return self.gru.context_gates(inp)

    def step(
        self, net: torch.Tensor, gates: torch.Tensor, corr: torch.Tensor, resid: torch.Tensor, dz: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One GRU step with the context's share precomputed by :meth:`context_gates` (see ``forward``)."""
        expected = {"net": self.hidden_dim, "gates": 3 * self.hidden_dim, "corr": self.corr_planes, "resid": 3, "dz": 1}
        tensors = {"net": net, "gates": gates, "corr": corr, "resid": resid, "dz": dz}
        for name, t in tensors.items():
            if t.dim() != 4 or t.shape[1] != expected[name] or t.shape[0] != net.shape[0] or t.shape[2:] != net.shape[2:]:
                raise ValueError(
                    f"UpdateBlock: {name} must be (P, {expected[name]}, H, W) with P, H, W of net "
                    f"{tuple(net.shape)}, got {tuple(t.shape)}"
                )
        x = torch.cat([self.corr_encoder(corr), self.flow_encoder(resid), self.dz_encoder(dz)], dim=1)
        net = self.gru.step(net, gates, x)
        return net, self.delta(net), self.weight(net)

    def forward(
        self, net: torch.Tensor, inp: torch.Tensor, corr: torch.Tensor, resid: torch.Tensor, dz: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """net (P, hidden, H, W), inp (P, context, H, W), corr (P, corr_planes, H, W),
        resid (P, 3, H, W), dz (P, 1, H, W) -> new net, revisions (P, 3, H, W), weight logits (P, 3, H, W)."""
        if inp.dim() != 4 or inp.shape[0] != net.shape[0] or inp.shape[2:] != net.shape[2:]:
            raise ValueError(f"UpdateBlock: inp must be (P, {self.context_dim}, H, W) with P, H, W of net "
                             f"{tuple(net.shape)}, got {tuple(inp.shape)}")
        return self.step(net, self.context_gates(inp), corr, resid, dz)
