"""bench_refine.py with every NetworkEstimator forced to channels-first convolutions.

    python benchmarks/small_synth/remeasured/channels_first_driver.py --data D --seed 11 \
        --methods small-synth --modes rgb --threads 1 --variants 'batched=object_batch:none'

Checks whether the channels-last default changes a held-out figure (it rounds differently).
"""
import os
import runpy
import sys

import cir.model.estimator as estimator

BENCHMARKS = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
_init = estimator.NetworkEstimator.__init__


def _channels_first(self, *args, **kwargs):
    kwargs["channels_last"] = False
    _init(self, *args, **kwargs)


estimator.NetworkEstimator.__init__ = _channels_first
sys.path.insert(0, BENCHMARKS)
sys.argv = ["bench_refine.py"] + sys.argv[1:]
runpy.run_path(os.path.join(BENCHMARKS, "bench_refine.py"), run_name="__main__")
