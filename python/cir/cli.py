"""The ``cir`` command line: a thin dispatcher.

Each sub-command lives in the module that owns its capability. Such a module
defines ``configure_parser(parser)`` and ``run(args) -> int``; it is imported
only when its command runs, so ``cir --help`` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "eval": ("cir.eval.cli", "BOP19 scores (VSD, MSSD, MSPD recall and their average) of a results CSV"),
    "synth": ("cir.data.synth", "write a synthetic BOP-format dataset (procedural or given objects)"),
    "refine": ("cir.refine.cli_refine", "refine the poses of a BOP results CSV (DIS flow or a learned model)"),
    "estimate": ("cir.estimate.cli_estimate", "6D poses from detections (BOP default-detections JSON), no initial pose"),
    "track": ("cir.track.cli_track", "6D poses through each scene of a dataset as a video, from its first frame's poses"),
    "viz": ("cir.refine.viz", "overlay PNGs: model contours at the initial and refined poses"),
    "train": ("cir.train.cli", "train the CIR network on a BOP-format dataset (checkpoints, --resume, CSV log)"),
    "plot-train": ("cir.train.plot", "PNG of a training run's loss, pose errors and validation AR"),
    "demo": ("cir.demo", "synthesise a scene, perturb, refine, score: the before/after table"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cir", description="Coupled Iterative Refinement for 6D object pose.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        # no -h here: the command's own parser answers --help with its options
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0 if argv else 2
    if argv[0] == "--version":
        from . import __version__

        print(f"cir {__version__}")
        return 0
    if argv[0] not in COMMANDS:
        parser.error(f"unknown command {argv[0]!r}; choose from {', '.join(COMMANDS)}")
    # the command's module adds its own options, imported only now
    name = argv[0]
    module = importlib.import_module(COMMANDS[name][0])
    full = argparse.ArgumentParser(prog=f"cir {name}", description=COMMANDS[name][1])
    module.configure_parser(full)
    args = full.parse_args(argv[1:])
    from .io import Interrupts

    try:
        with Interrupts():  # SIGTERM too ends in KeyboardInterrupt, which commands catch to keep their work
            return int(module.run(args) or 0)
    except KeyboardInterrupt:  # commands keep their finished work themselves; here: no traceback
        print(f"cir {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
