"""Hot-path operations, each with a C++ kernel and a pure-PyTorch twin.

* :class:`CorrPyramid` - multi-level correlation lookup (all-pairs or on-the-fly);
* :func:`bilinear_sample` - bilinear sampling at pixel coordinates;
* :func:`bdpnp` - the BD-PnP Gauss-Newton pose solver; :func:`bdpnp_unchecked` is the
  same solver without the full-tensor input scans, for inner loops whose inputs were
  checked once, returning :class:`BdpnpSolution` (poses and per-step solvable flags).

Every op takes ``backend="auto" | "native" | "torch"``; see :func:`backends`.
"""
from ._backend import backends
from .bdpnp import BdpnpSolution, bdpnp, bdpnp_unchecked
from .corr import CorrPyramid
from .sampling import bilinear_sample

__all__ = ["BdpnpSolution", "CorrPyramid", "bilinear_sample", "bdpnp", "bdpnp_unchecked", "backends"]
