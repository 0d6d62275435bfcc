"""Known-answer fixtures for tests and benchmarks (public, but never imported by ``import cir``).

* :func:`bdpnp_problem` - a BD-PnP instance whose targets come exactly from a known pose;
* :class:`OracleEstimator` - a correspondence estimator whose targets are induced by the
  ground-truth pose, so a correct refinement loop must reach the truth. Importing this
  package registers it as the estimator ``"oracle"`` (:func:`cir.refine.estimators.make_estimator`).
"""
from .oracle import OracleEstimator
from .problems import BdpnpProblem, bdpnp_problem

__all__ = ["OracleEstimator", "BdpnpProblem", "bdpnp_problem"]

from ..refine.estimators import register_estimator  # noqa: E402  (after the fixtures it registers)

register_estimator("oracle", OracleEstimator)
