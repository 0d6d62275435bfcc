"""Models shipped inside the package, by name: ``cir.Refiner.from_pretrained("small-synth")``.

``small-synth`` is the ``small`` network at 128 x 96 crops, trained by ``cir
train`` on ``cir synth`` data with procedural objects only (no BOP data, no
outside weights); docs/shipped-model.md gives the commands and its scores on
held-out objects. It has an RGB-D and an RGB network; the refiner picks by
whether an image comes with depth. How each preset refines with it is
:mod:`cir.refine.shipped`.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

WEIGHTS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "weights")


@dataclass(frozen=True)
class PretrainedModel:
    name: str
    rgbd_file: str  # inside WEIGHTS_DIR
    rgb_file: str | None
    precision: str = "float32"  # both networks' NetworkEstimator.precision

    def path(self, rgb: bool = False) -> str:
        name = self.rgb_file if rgb else self.rgbd_file
        if name is None:
            raise ValueError(f"pretrained model {self.name!r} has no {'RGB' if rgb else 'RGB-D'} network")
        path = os.path.join(WEIGHTS_DIR, name)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"pretrained model {self.name!r}: weights file missing from the installation: {path}")
        return path


PRETRAINED: dict[str, PretrainedModel] = {
    "small-synth": PretrainedModel(
        name="small-synth", rgbd_file="small-synth-rgbd.pth", rgb_file="small-synth-rgb.pth",
        # mixed (bfloat16 but the feature encoder) where the CPU has bfloat16 instructions, else float32
        precision="auto",
    ),
}
# The model Refiner() uses when no weights are named (None: DIS flow).
DEFAULT_MODEL: str | None = "small-synth"


def get_pretrained(name: str) -> PretrainedModel:
    if name not in PRETRAINED:
        raise ValueError(f"unknown pretrained model {name!r}; the package ships {sorted(PRETRAINED)}")
    return PRETRAINED[name]


def load_estimators(name: str, **kwargs: Any):
    """(RGB-D estimator, RGB estimator or None) of a shipped model."""
    from .estimator import NetworkEstimator

    model = get_pretrained(name)
    kwargs = {"precision": model.precision} | kwargs
    rgbd = NetworkEstimator.from_checkpoint(model.path(False), **kwargs)
    rgb = NetworkEstimator.from_checkpoint(model.path(True), **kwargs) if model.rgb_file else None
    return rgbd, rgb


def export_weights(checkpoint: str | os.PathLike, out: str | os.PathLike, **meta: Any) -> str:
    """Write the network of a training checkpoint (``cir train``'s last.pth) without its optimiser state."""
    import torch

    from .checkpoint import load_network, save

    payload = torch.load(checkpoint, map_location="cpu", weights_only=True)
    network = load_network(payload)
    trained = {"step": int(payload.get("step", -1))}
    if isinstance(payload.get("meta"), dict) and "trainer" in payload["meta"]:
        trained["trainer"] = payload["meta"]["trainer"]
    save(network, out, **trained, **meta)
    return os.fspath(out)
