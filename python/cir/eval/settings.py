"""The BOP19 evaluation settings (thresholds, tolerances), in one place."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["EvalSettings", "METRICS"]

METRICS = ("vsd", "mssd", "mspd")


def _steps(start: float, stop: float, step: float) -> tuple[float, ...]:
    # np.arange, not round numbers: these are the toolkit's exact floats
    # (0.15000000000000002, ...), and they decide ties on the strict '<'.
    return tuple(float(x) for x in np.arange(start, stop, step))


@dataclass
class EvalSettings:
    """BOP19 settings; the defaults are the challenge's.

    Attributes:
        vsd_delta: visibility tolerance in mm (the BOP toolkit uses 5 for ITODD, 15 elsewhere).
        vsd_taus: misalignment tolerances, fractions of the diameter.
        vsd_thresholds: correctness thresholds on VSD.
        mssd_thresholds: on MSSD / diameter.
        mspd_thresholds: on MSPD in px x ``mspd_reference_width`` / image width.
        visib_gt_min: < 0 finds the ``inst_count`` most visible GT instances
            of each target; >= 0 every instance at least this visible.
        max_sym_disc_step: symmetry discretisation (see ``cir.geometry.symmetry``).
        metrics: which errors to compute; the average recall is their mean.
    """

    vsd_delta: float = 15.0
    vsd_taus: tuple[float, ...] = field(default_factory=lambda: _steps(0.05, 0.51, 0.05))
    vsd_thresholds: tuple[float, ...] = field(default_factory=lambda: _steps(0.05, 0.51, 0.05))
    mssd_thresholds: tuple[float, ...] = field(default_factory=lambda: _steps(0.05, 0.51, 0.05))
    mspd_thresholds: tuple[float, ...] = field(default_factory=lambda: _steps(5, 51, 5))
    mspd_reference_width: float = 640.0
    visib_gt_min: float = -1.0
    vsd_normalized_by_diameter: bool = True
    max_sym_disc_step: float = 0.01
    metrics: tuple[str, ...] = METRICS

    def __post_init__(self):
        unknown = set(self.metrics) - set(METRICS)
        if unknown or not self.metrics:
            raise ValueError(f"metrics must be a non-empty subset of {METRICS}, got {self.metrics}")
        for name in ("vsd_taus", "vsd_thresholds", "mssd_thresholds", "mspd_thresholds"):
            values = getattr(self, name)
            if len(values) == 0 or not all(np.isfinite(v) and v > 0 for v in values):
                raise ValueError(f"{name} must be positive numbers, got {values}")

    def thresholds(self, metric: str) -> tuple[float, ...]:
        return {"vsd": self.vsd_thresholds, "mssd": self.mssd_thresholds, "mspd": self.mspd_thresholds}[metric]

    def settings_count(self, metric: str) -> int:
        """Error values per (estimate, GT) pair: one per tau for VSD, else 1."""
        return len(self.vsd_taus) if metric == "vsd" else 1
