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
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cir", description="Coupled Iterative Refinement for 6D object pose.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    # Two passes: find the command first, then let its module add its own options.
    known, _ = parser.parse_known_args(argv)
    if known.command is None:
        parser.print_help()
        return 2
    module = importlib.import_module(known._module)
    full = argparse.ArgumentParser(prog=f"cir {known.command}", description=COMMANDS[known.command][1])
    module.configure_parser(full)
    args = full.parse_args(argv[1:])
    return int(module.run(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
