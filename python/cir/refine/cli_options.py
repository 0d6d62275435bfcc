"""Command-line options of the refiner that every dataset command shares (``cir refine``, ``cir estimate``)."""
from __future__ import annotations

import argparse

from ..model.estimator import PRECISION_CHOICES


def add_schedule_argument(parser: argparse.ArgumentParser) -> None:
    """``--set FIELD=VALUE``, shared by ``cir refine`` and ``cir estimate``."""
    parser.add_argument("--set", dest="schedule", action="append", default=[], metavar="FIELD=VALUE",
                        help="change one setting of the preset's schedule (cir.RefineConfig), in both modes; "
                             "repeatable, e.g. --set num_views=3 --set inner_loops=3x10 --set skip_mm=none")


def add_precision_argument(parser: argparse.ArgumentParser) -> None:
    """``--precision``, shared by ``cir refine`` and ``cir estimate``."""
    parser.add_argument("--precision", choices=PRECISION_CHOICES, default=None,
                        help="the learned network's convolution precision on the CPU: float32, bfloat16, mixed "
                             "(bfloat16 but the feature encoder; both faster only on CPUs with bfloat16 "
                             "instructions, see docs/refining.md) or auto (mixed where the CPU has them); default: the "
                             "model's own (auto for the shipped model, float32 for a checkpoint)")
