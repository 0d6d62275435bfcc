"""``python -m cir ...`` (and ``torchrun ... -m cir refine ...``): the ``cir`` command."""
import sys

from .cli import main

sys.exit(main())
