"""cir.eval: BOP19 evaluation of 6D pose estimates.

Error functions, drop-in for ``bop_toolkit_lib.pose_error`` (R 3x3, t 3x1 in
mm, errors in mm / pixels)::

    from cir.eval import mssd, mspd, vsd, symmetries
    syms = symmetries(models_info[obj_id])
    e = mssd(R_e, t_e, R_g, t_g, pts_mm, syms)

Many poses at once: :func:`mssd_batched`, :func:`mspd_batched` (torch, CPU or
CUDA). Scores of a BOP results CSV (``cir eval`` on the command line)::

    from cir.eval import score_results
    scores = score_results("/data/ycbv", "cir_ycbv-test.csv")
    scores.average_recall, scores.per_object(), scores.to_json()

Whether one run beats another on the same targets, beyond the targets' spread::

    from cir.eval import paired_difference
    d = paired_difference(scores_a.per_target(), scores_b.per_target())
    d.difference, (d.low, d.high)
"""
from cir.geometry.symmetry import symmetries

from .batched import mspd_batched, mssd_batched
from .paired import PairedDifference, paired_difference
from .pose_error import mspd, mssd
from .render_adapter import DepthRenderer
from .score import Scores, score_estimates, score_results
from .settings import EvalSettings
from .vsd import vsd

__all__ = [
    "mssd", "mspd", "vsd", "symmetries", "mssd_batched", "mspd_batched",
    "score_results", "score_estimates", "Scores", "EvalSettings", "DepthRenderer",
    "paired_difference", "PairedDifference",
]
