"""Validation during training: refine held-out images with the current network, score with ``cir.eval``.

The initial poses are the held-out ground truth perturbed with the paper's
noise, drawn once (fixed seed), so every validation of a run sees the same
problems and the recall curves are comparable across steps.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

METRICS = ("vsd", "mssd", "mspd")
FIELDS = ("step", "ar", "ar_init", *(f"ar_{m}" for m in METRICS), "objects", "val_s")


@dataclass
class ValidationConfig:
    dataset: str  # BOP dataset root of held-out images (e.g. ``cir synth`` with another seed)
    split: str = "test"
    every: int = 500  # validate every this many steps (and after the last)
    outer_loops: int = 2
    inner_loops: int = 10
    num_views: int | None = None  # None: 7 for RGB-D, 13 for RGB
    seed: int = 0  # of the perturbation of the held-out poses

    def validate(self) -> "ValidationConfig":
        for name in ("every", "outer_loops", "inner_loops"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"ValidationConfig: {name} must be a positive int, got {v!r}")
        return self


class Validator:
    """Loads the held-out split once; ``validator(network)`` returns its average recalls.

    Raises before training when the split is missing, empty, or lacks depth for an RGB-D run.
    """

    def __init__(self, config: ValidationConfig, *, rgb_only: bool):
        from ..data.bop import BopDataset
        from ..data.objects import Objects
        from ..eval import score_estimates
        from ..data.perturb import perturbed_ground_truth

        self.config = config.validate()
        self.rgb_only = rgb_only
        self.dataset = BopDataset(config.dataset, config.split)
        self.init = perturbed_ground_truth(self.dataset, seed=config.seed)
        if not self.init:
            raise ValueError(f"validation: split {config.split!r} of {config.dataset!r} has no annotated object")
        if not rgb_only:
            for key in {(e.scene_id, e.im_id) for e in self.init}:
                if not self.dataset.image(*key).has_depth():
                    raise ValueError(f"validation: image {key[1]} of scene {key[0]} in {config.dataset!r} has no "
                                     f"depth; RGB-D validation needs depth")
        self.objects = Objects(self.dataset.load_objects(sorted({e.obj_id for e in self.init})))
        self.ar_init = score_estimates(self.dataset, self.init).average_recall

    def __call__(self, network: Any, backend: str = "auto") -> dict[str, float]:
        import time

        from ..eval import score_estimates
        from ..model import NetworkEstimator
        from ..refine.dataset import refine_estimates
        from ..refine.presets import RefineConfig
        from ..refine.refiner import Refiner

        c = self.config
        start = time.perf_counter()
        was_training = network.training
        network.eval()
        try:
            refiner = Refiner(estimator=NetworkEstimator(network, backend=backend), objects=self.objects,
                              config=RefineConfig(outer_loops=c.outer_loops, inner_loops=c.inner_loops,
                                                  num_views=c.num_views))
            run = refine_estimates(self.dataset, self.init, refiner, mode="rgb" if self.rgb_only else "rgbd",
                                   progress=False, report=lambda message: None)
        finally:
            network.train(was_training)
        scores = score_estimates(self.dataset, run.estimates)
        out = {"ar": scores.average_recall, "ar_init": self.ar_init, "objects": float(run.objects)}
        out.update({f"ar_{m}": scores.average_recall_of(m) for m in METRICS})
        out["val_s"] = time.perf_counter() - start
        return out
