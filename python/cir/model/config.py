"""Sizes of the CIR network, as a plain dataclass with named presets.

``paper`` reproduces the authors' released models (their ``base.gin``:
hdim = cdim = fdim = 128, a 4-level correlation pyramid of radius 3, 240 x 320
crops). The context encoder outputs ``hidden_dim + context_dim`` = 256
channels, split into the GRU's initial hidden state and its context input.
``small`` is sized for CPU inference and training; see ``benchmarks/bench_model.py``
for the measured trade-off that picked it. ``tiny`` keeps ``small``'s encoders and halves
the widths of everything that runs in the inner loop.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Mapping


@dataclass(frozen=True)
class NetworkConfig:
    """Every width of the network; the defaults are the ``paper`` preset (RGB-D)."""

    feature_dim: int = 128  # feature encoder output (correlation features)
    hidden_dim: int = 128  # GRU hidden state
    context_dim: int = 128  # GRU context input; context encoder outputs hidden_dim + context_dim
    encoder_dim: int = 32  # base width of both encoders: stages of 1x, 2x, 4x this
    corr_levels: int = 4
    corr_radius: int = 3
    corr_hidden: int = 128  # correlation encoder width
    motion_hidden: int = 128  # first (7x7) conv of the residual and depth-residual encoders
    motion_dim: int = 64  # output width of each of those two encoders
    head_dim: int = 128  # hidden width of the revision and weight heads
    agg_dim: int = 128  # width of the RGB-only aggregation head
    crop_height: int = 240  # crop size the network was sized (and trained) for
    crop_width: int = 320
    rgb_only: bool = False  # RGB variant: adds the aggregation head and two depth planes to the correlation input
    grad_clip: float = 0.01  # gradient limit of the clipping layers on the GRU inputs
    # the inner-loop conventions the weights were trained with (cir.model.conventions):
    # "cir" for networks trained here, "authors" for the authors' released checkpoints
    conventions: str = "cir"

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "conventions":
                from .conventions import CONVENTIONS

                if value not in CONVENTIONS:
                    raise ValueError(f"NetworkConfig: conventions must be one of {CONVENTIONS}, got {value!r}")
            elif f.name == "rgb_only":
                if not isinstance(value, bool):
                    raise TypeError(f"NetworkConfig: rgb_only must be a bool, got {value!r}")
            elif f.name == "grad_clip":
                if not isinstance(value, (int, float)) or not value > 0:
                    raise ValueError(f"NetworkConfig: grad_clip must be a positive number, got {value!r}")
            elif f.name == "corr_radius":
                if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                    raise ValueError(f"NetworkConfig: corr_radius must be an int >= 0, got {value!r}")
            elif not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"NetworkConfig: {f.name} must be a positive int, got {value!r}")
        if self.crop_height % 4 or self.crop_width % 4:
            raise ValueError(
                f"NetworkConfig: crop_height and crop_width must be multiples of 4 (the 1/4 grid), "
                f"got {self.crop_height}x{self.crop_width}"
            )

    @property
    def corr_planes(self) -> int:
        """Channels entering the correlation encoder: L (2r+1)^2, plus 2 depth planes in RGB mode."""
        return self.corr_levels * (2 * self.corr_radius + 1) ** 2 + (2 if self.rgb_only else 0)

    @property
    def grid_size(self) -> tuple[int, int]:
        """(H4, W4): the correspondence grid of a crop."""
        return self.crop_height // 4, self.crop_width // 4

    @property
    def min_crop_side(self) -> int:
        """Smallest crop width or height (pixels) the network runs on: the correlation pyramid halves
        the 1/4 grid ``corr_levels - 1`` times and its coarsest level needs 2 cells per side."""
        return 4 * 2 * 2 ** (self.corr_levels - 1)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "NetworkConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"NetworkConfig.from_dict: unknown fields {unknown}")
        return cls(**dict(values))

    @classmethod
    def paper(cls, rgb_only: bool = False, conventions: str = "cir") -> "NetworkConfig":
        """The authors' sizes (checkpoint compatible); ``conventions="authors"`` for their weights."""
        return cls(rgb_only=rgb_only, conventions=conventions)

    @classmethod
    def small(cls, rgb_only: bool = False) -> "NetworkConfig":
        """CPU-sized: half the paper's widths at 160 x 224 crops (a 40 x 56 grid), 0.96 M parameters.

        Why (benchmarks/bench_model.py --threads 1, this machine, 7 renders, one
        object, native backend): one inner iteration takes 0.22 s against 1.88 s
        for ``paper`` (8.6x), one begin 0.67 s against 5.1 s, so the paper's
        4 x 40 schedule is ~38 s per object instead of ~320 s, and a training
        step (3 revises with BD-PnP, forward + backward) 3.3 s instead of 28 s.
        The all-pairs volume is 373 MB instead of 1714 MB, so several objects
        still batch under the 2 GiB ``auto`` budget. Halving the widths alone (at
        240 x 320: 0.53 s) or shrinking the crop alone (0.77 s) is not enough; it
        takes both. The pyramid keeps the paper's 4 levels of radius 3 (the
        coarsest level of the 40 x 56 grid is 5 x 7).
        """
        return cls(
            feature_dim=64,
            hidden_dim=64,
            context_dim=64,
            encoder_dim=16,
            corr_levels=4,
            corr_radius=3,
            corr_hidden=64,
            motion_hidden=32,
            motion_dim=32,
            head_dim=64,
            agg_dim=64,
            crop_height=160,
            crop_width=224,
            rgb_only=rgb_only,
        )

    @classmethod
    def tiny(cls, rgb_only: bool = False) -> "NetworkConfig":
        """``small``'s encoders with a GRU, motion encoders and heads half as wide, at 160 x 120 crops.

        Why (``benchmarks/profile_refine.py --set outer_loops:3,inner_loops:10,num_views:3x3x7,
        skip_mm:none,crop_size:160x120 --threads 1``, one image of seed 11, untrained weights of each
        size, run one after the other): 5.1 s per object against 11.5 s for ``small`` (0.44x). The
        revises fall from 8.2 to 2.5 s (the GRU's 3x3 convolutions scale with the square of its
        width); the begin from 2.8 to 2.1 s. Halving the encoders as well gave 4.5 s, so the
        correlation features keep ``small``'s width, and a ``small`` network's encoders can start
        a ``tiny`` one (:func:`cir.model.checkpoint.warm_start` with ``modules``).
        """
        return replace(
            cls.small(rgb_only=rgb_only),
            hidden_dim=32,
            context_dim=32,
            corr_hidden=32,
            motion_hidden=16,
            motion_dim=16,
            head_dim=32,
            agg_dim=32,
            crop_height=120,
            crop_width=160,
        )


PRESETS = ("paper", "small", "tiny")


def get_config(name: str, **overrides: Any) -> NetworkConfig:
    """A preset by name (``"paper"``, ``"small"`` or ``"tiny"``) with optional field overrides."""
    if name not in PRESETS:
        raise ValueError(f"get_config: name must be one of {PRESETS}, got {name!r}")
    base = {"paper": NetworkConfig.paper, "small": NetworkConfig.small, "tiny": NetworkConfig.tiny}[name]()
    return replace(base, **overrides) if overrides else base
