"""``python -m cir.train DATASET --out DIR ...``: the same as ``cir train``; the form ``torchrun`` launches."""
from __future__ import annotations

import argparse
import sys

from .cli import configure_parser, run

if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m cir.train", description="train the CIR network")
    configure_parser(parser)
    sys.exit(run(parser.parse_args()))
