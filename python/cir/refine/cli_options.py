"""Command-line options that every dataset command shares (``cir refine``, ``cir estimate``, ``cir track``)."""
from __future__ import annotations

import argparse

from ..model.estimator import PRECISION_CHOICES
from .presets import PRESET_NAMES


def add_dataset_arguments(parser: argparse.ArgumentParser) -> None:
    """``--dataset``, ``--split``, ``--models``."""
    parser.add_argument("--dataset", required=True, help="BOP dataset folder (camera.json, models/, split folders)")
    parser.add_argument("--split", default="test", help="split folder (default: test)")
    parser.add_argument("--models", default="models", help="models folder inside the dataset (default: models)")


def add_model_arguments(parser: argparse.ArgumentParser, preset_help: str = "speed / accuracy trade-off") -> None:
    """``--mode``, ``--weights`` or ``--flow``, ``--preset``, ``--set``, ``--threads``, ``--precision``."""
    parser.add_argument("--mode", choices=("rgbd", "rgb"), default="rgbd", help="use the depth images (rgbd) or not (rgb)")
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--weights", help="a learned model: a checkpoint file or a shipped model's name "
                                          "(default: the shipped small-synth)")
    source.add_argument("--flow", choices=("dis",), default=None, help="training-free DIS correspondences instead")
    parser.add_argument("--preset", choices=PRESET_NAMES, default="default", help=preset_help)
    add_schedule_argument(parser)
    parser.add_argument("--threads", type=int, default=0,
                        help="torch CPU threads (default 0: torch's own setting, all cores; pass 1 on a machine "
                             "busy with other work, where OpenMP threads spin-waiting for a core slow BD-PnP down)")
    add_precision_argument(parser)


def add_run_arguments(parser: argparse.ArgumentParser, unit: str = "images") -> None:
    """``--resume``, ``--quiet``."""
    parser.add_argument("--resume", action="store_true",
                        help=f"continue an interrupted run from OUT.partial, skipping the {unit} it holds")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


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
