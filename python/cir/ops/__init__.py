"""Hot-path operations, each with a C++ kernel and a pure-PyTorch twin.

* :class:`CorrPyramid` - multi-level correlation lookup (all-pairs or on-the-fly);
* :func:`bilinear_sample` - bilinear sampling at pixel coordinates;
* :func:`bdpnp` - the BD-PnP Gauss-Newton pose solver.

Every op takes ``backend="auto" | "native" | "torch"``; see :func:`backends`.
"""
from ._backend import backends
from .bdpnp import bdpnp
from .corr import CorrPyramid
from .sampling import bilinear_sample

__all__ = ["CorrPyramid", "bilinear_sample", "bdpnp", "backends"]
