"""cir.model: the learned CIR network and its correspondence estimator.

* :class:`NetworkConfig` with presets ``paper`` (the authors' sizes; their
  checkpoints load with ``strict=True``) and ``small`` (CPU-sized);
* :class:`CIRNetwork` - feature and context encoders, update operator, RGB aggregation head;
* :class:`NetworkEstimator` - the network as a ``cir.refine`` correspondence estimator;
* :func:`load_state_dict_compat`, :func:`load_network`, :func:`save` - checkpoints.
"""
from .checkpoint import load_network, load_state_dict_compat, save
from .config import PRESETS, NetworkConfig, get_config
from .estimator import NetworkEstimator, NetworkState
from .network import CIRNetwork

__all__ = [
    "NetworkConfig",
    "PRESETS",
    "get_config",
    "CIRNetwork",
    "NetworkEstimator",
    "NetworkState",
    "load_state_dict_compat",
    "load_network",
    "save",
]
