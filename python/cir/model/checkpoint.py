"""Loading and saving network weights, including the authors' released ``.pth`` files.

The released files are bare state dicts saved from ``DistributedDataParallel``
(every key starts with ``module.``). cir's own files (:func:`save`) wrap the
state dict with the :class:`NetworkConfig` that built it, so
:func:`load_network` can rebuild the network without being told its sizes.
"""
from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any, Optional, Union

import torch

from .config import NetworkConfig
from .network import CIRNetwork

FORMAT = "cir-network/1"
PREFIX = "module."
PathOrDict = Union[str, "os.PathLike[str]", Mapping]


def _read(path_or_dict: PathOrDict, map_location: Any = "cpu") -> Mapping:
    if isinstance(path_or_dict, Mapping):
        return path_or_dict
    if not isinstance(path_or_dict, (str, os.PathLike)):
        raise TypeError(
            f"load_state_dict_compat: path_or_dict must be a path or a mapping, got {type(path_or_dict).__name__}"
        )
    if not os.path.isfile(path_or_dict):
        raise FileNotFoundError(f"load_state_dict_compat: no checkpoint file at {os.fspath(path_or_dict)!r}")
    return read_weights_file(path_or_dict, map_location)


def read_weights_file(path: Union[str, "os.PathLike[str]"], map_location: Any = "cpu") -> Mapping:
    """``torch.load`` of a weights file; ``ValueError`` naming the file and what is wrong with it
    (empty, text, truncated, not a dict) instead of torch's unpickling errors."""
    path = os.fspath(path)
    try:
        # weights_only: a checkpoint is data, never code to run
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as err:  # torch raises EOFError, UnpicklingError, RuntimeError, ... by how the file is broken
        raise ValueError(f"{path}: not a readable weights file: {_weights_problem(path, err)}") from None
    if not isinstance(obj, Mapping):
        raise ValueError(f"{path}: not a weights file: it holds a {type(obj).__name__}, not a state dict")
    return obj


def _weights_problem(path: str, err: Exception) -> str:
    size = os.path.getsize(path)
    if size == 0:
        return "the file is empty"
    with open(path, "rb") as f:
        head = f.read(512)
    if head.startswith(b"PK"):  # torch.save's zip format whose end is missing or damaged
        return f"truncated or damaged ({size} bytes; {type(err).__name__}: {str(err).splitlines()[0][:120]})"
    if head and all(32 <= b < 127 or b in b"\t\r\n" for b in head):
        return "it is a text file, not a PyTorch (.pth) file"
    return f"not a PyTorch (.pth) file or damaged ({type(err).__name__}: {str(err).splitlines()[0][:120] if str(err) else ''})"


def load_state_dict_compat(path_or_dict: PathOrDict, map_location: Any = "cpu") -> dict[str, torch.Tensor]:
    """A plain ``{name: tensor}`` state dict from a file or mapping.

    Accepts a bare state dict (the authors' files), a cir checkpoint from :func:`save`,
    or a ``{"state_dict": ...}`` / ``{"model": ...}`` wrapper; strips a leading ``module.``.
    """
    obj = _read(path_or_dict, map_location)
    for key in ("state_dict", "model"):
        if key in obj and isinstance(obj[key], Mapping):
            obj = obj[key]
            break
    out: dict[str, torch.Tensor] = {}
    for name, value in obj.items():
        if not isinstance(name, str) or not isinstance(value, torch.Tensor):
            raise ValueError(
                f"load_state_dict_compat: entry {name!r} is not a tensor ({type(value).__name__}); "
                "this is not a state dict"
            )
        out[name[len(PREFIX):] if name.startswith(PREFIX) else name] = value
    return out


def saved_config(path_or_dict: PathOrDict, map_location: Any = "cpu") -> Optional[NetworkConfig]:
    """The config stored by :func:`save`, or None for files without one (the authors')."""
    obj = _read(path_or_dict, map_location)
    cfg = obj.get("config") if isinstance(obj.get("config"), Mapping) else None
    return NetworkConfig.from_dict(cfg) if cfg is not None else None


def infer_config(state_dict: Mapping[str, torch.Tensor]) -> NetworkConfig:
    """The ``paper`` config with the authors' conventions (a file without a config is theirs),
    RGB or RGB-D by the presence of the aggregation head's weights."""
    return NetworkConfig.paper(rgb_only=any(k.startswith("agg.") for k in state_dict), conventions="authors")


def load_into(network: CIRNetwork, state_dict: Mapping[str, torch.Tensor]) -> None:
    """``network.load_state_dict(state_dict, strict=True)`` with errors that name each bad entry."""
    expected = network.state_dict()
    missing = sorted(set(expected) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(expected))
    wrong = [
        f"{k}: checkpoint {tuple(state_dict[k].shape)}, network {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state_dict and tuple(state_dict[k].shape) != tuple(v.shape)
    ]
    if missing or unexpected or wrong:
        parts = []
        if wrong:
            parts.append("shape mismatch for " + "; ".join(wrong[:8]) + (" ..." if len(wrong) > 8 else ""))
        if missing:
            parts.append(f"missing keys {missing[:8]}" + (" ..." if len(missing) > 8 else ""))
        if unexpected:
            parts.append(f"unexpected keys {unexpected[:8]}" + (" ..." if len(unexpected) > 8 else ""))
        raise ValueError(
            "checkpoint does not fit the network (config "
            f"rgb_only={network.config.rgb_only}, hidden_dim={network.config.hidden_dim}): " + " | ".join(parts)
        )
    network.load_state_dict(state_dict, strict=True)


def load_network(
    path_or_dict: PathOrDict, config: Optional[NetworkConfig] = None, map_location: Any = "cpu"
) -> CIRNetwork:
    """Build a :class:`CIRNetwork` and load weights strictly.

    The config is, in order: ``config`` if given, the one saved by :func:`save`, or the
    ``paper`` config inferred from the keys (authors' files).
    """
    obj = _read(path_or_dict, map_location)
    state_dict = load_state_dict_compat(obj)
    if config is None:
        config = saved_config(obj) or infer_config(state_dict)
    network = CIRNetwork(config)
    load_into(network, state_dict)
    return network


def warm_start(network: CIRNetwork, path_or_dict: PathOrDict, map_location: Any = "cpu",
               modules: Sequence[str] | None = None) -> dict[str, list[str]]:
    """Initialise ``network`` from another network's weights, e.g. an RGB network from an RGB-D one.

    Entries of the same name and shape are copied. A weight that only gained input channels
    (the RGB correlation encoder takes two depth planes after the correlation planes) gets the
    old weights in its leading channels and zeros in the new ones, so it starts out ignoring
    them. Entries only the network has (the RGB aggregation head) keep their initialisation;
    entries only the file has are ignored. Any other shape difference is an error naming it.

    ``modules`` (top-level module names, e.g. ``("fnet", "cnet")``) takes only those modules'
    entries, for a network of other widths: a ``tiny`` network from a ``small`` one's encoders.
    Then the rest keeps its initialisation (under "kept"), and so does an entry of these modules
    whose shape differs (under "reshaped": the context encoder's output layer, which splits
    into the GRU's hidden state and context).
    Returns ``{"copied": [...], "widened": [...], "kept": [...], "reshaped": [...], "ignored": [...]}``.
    """
    if modules is not None:
        known = sorted(dict(network.named_children()))
        modules = list(modules)
        unknown = [m for m in modules if m not in known]
        if not modules or unknown:
            raise ValueError(f"warm_start: modules must name some of the network's modules {known}, got {modules}")
    source = load_state_dict_compat(path_or_dict, map_location)
    target = network.state_dict()  # shares storage with the parameters: copies below are in place
    report: dict[str, list[str]] = {"copied": [], "widened": [], "kept": [], "reshaped": [], "ignored": []}
    wrong = []
    for name, value in target.items():  # check everything before changing anything
        old = source.get(name)
        if old is None or (modules is not None and name.split(".", 1)[0] not in modules):
            report["kept"].append(name)
        elif old.shape == value.shape:
            report["copied"].append(name)
        elif (old.dim() == value.dim() >= 2 and old.shape[0] == value.shape[0]
              and old.shape[2:] == value.shape[2:] and old.shape[1] < value.shape[1]):
            report["widened"].append(name)
        elif modules is not None:
            report["reshaped"].append(name)
        else:
            wrong.append(f"{name}: file {tuple(old.shape)}, network {tuple(value.shape)}")
    if wrong:
        raise ValueError("warm_start: the weights do not fit the network (same preset and sizes needed): "
                         + "; ".join(wrong[:8]) + (" ..." if len(wrong) > 8 else ""))
    if not report["copied"]:
        raise ValueError("warm_start: no entry of the file matches the network; is it a CIR network?")
    report["ignored"] = sorted(set(source) - set(target))
    with torch.no_grad():
        for name in report["copied"]:
            target[name].copy_(source[name])
        for name in report["widened"]:
            old = source[name]
            target[name].zero_()
            target[name][:, : old.shape[1]].copy_(old)
    return report


def save(network: CIRNetwork, path: Union[str, "os.PathLike[str]"], **meta: Any) -> None:
    """Write the network's weights and config (plus JSON-able ``meta``) to ``path``."""
    if not isinstance(network, CIRNetwork):
        raise TypeError(f"save: network must be a CIRNetwork, got {type(network).__name__}")
    payload = {
        "format": FORMAT,
        "config": network.config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in network.state_dict().items()},
        "meta": dict(meta),
    }
    tmp = os.fspath(path) + ".tmp"
    torch.save(payload, tmp)
    os.replace(tmp, path)  # never leave a half-written checkpoint under the real name
