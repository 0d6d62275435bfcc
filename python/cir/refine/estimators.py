"""Correspondence estimators by name, and the one place that decides what a Refiner runs.

The registry maps a name to a factory: ``"dis"`` (OpenCV DIS flow, training-free),
``"network"`` (a learned checkpoint, ``path=...``); ``cir.testing`` adds
``"oracle"`` (ground truth) when imported. :func:`resolve_model` turns the
Refiner's ``model`` / ``preset`` / ``config`` into one :class:`ModeSetup` per
mode (RGB-D and RGB): an estimator and a schedule whose crop size is final.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, replace
from typing import Any, Callable

from ..model import NetworkEstimator
from ..model.pretrained import DEFAULT_MODEL, PRETRAINED
from .dis import DisEstimator
from .presets import DIS_OPTIONS, RefineConfig, preset as named_preset
from .shipped import shipped_schedule

_FACTORIES: dict[str, Callable[..., Any]] = {}


def register_estimator(name: str, factory: Callable[..., Any]) -> None:
    """Make ``make_estimator(name, **kwargs)`` call ``factory(**kwargs)``."""
    _FACTORIES[name] = factory


def make_estimator(name: str, **kwargs: Any) -> Any:
    if name not in _FACTORIES:
        raise ValueError(f"unknown estimator {name!r}; registered: {', '.join(sorted(_FACTORIES))}")
    return _FACTORIES[name](**kwargs)


register_estimator("dis", lambda preset="default", **kw: DisEstimator(**(DIS_OPTIONS.get(preset, {}) | kw)))
register_estimator("network", lambda path, **kw: NetworkEstimator.from_checkpoint(path, **kw))


@dataclass
class ModeSetup:
    """What refines the images of one mode (with or without depth)."""

    name: str  # "dis", a shipped model's name, "checkpoint" or "custom"
    estimator: Any
    config: RefineConfig  # crop_size resolved for this estimator
    fallback: bool = False  # a shipped RGB-D-only model's DIS stand-in for RGB images
    coarse: Any = None  # the estimator of the first config.coarse_loops outer loops (None without them)

    def with_config(self, config: RefineConfig) -> "ModeSetup":
        """This setup with another schedule, its coarse estimator made (or kept) as it names."""
        config = config.validate()
        coarse = None
        if config.coarse_loops:
            same = self.coarse is not None and self.config.coarse == config.coarse
            coarse = self.coarse if same else make_estimator(config.coarse)
        return replace(self, config=config, coarse=coarse)


def _setup(name: str, estimator: Any, config: RefineConfig, fallback: bool = False) -> ModeSetup:
    # the crop size is decided here, once: explicit, the network's, or the authors' 320 x 240
    config = replace(config, crop_size=config.crop_size_for(estimator))
    return ModeSetup(name, estimator, config, fallback).with_config(config)


def _dis(preset: str, config: RefineConfig | None) -> ModeSetup:
    est = make_estimator("dis", preset=preset)
    return _setup("dis", est, config or named_preset(preset))


def resolve_model(model: str | os.PathLike | None = None, *, preset: str = "default", config: RefineConfig | None = None,
                  estimator: Any = None, rgb_estimator: Any = None) -> dict[bool, ModeSetup]:
    """``{False: RGB-D setup, True: RGB setup}`` for a Refiner.

    Args:
        model: None (the shipped default), ``"dis"``, a shipped model's name or a checkpoint path.
        preset: ``fast`` / ``default`` / ``accurate`` / ``authors``; a shipped model names its own loops for
            each; ``default`` with a network of the authors' conventions (their checkpoints) is ``authors``.
        config: a full schedule, overriding the preset (not for a shipped model's DIS stand-in).
        estimator, rgb_estimator: custom estimators (override ``model``); RGB images go to
            ``rgb_estimator`` when given, else to ``estimator``.
    """
    if estimator is not None:
        learned = not isinstance(estimator, DisEstimator)
        cfg = config or named_preset(_preset_for(estimator, preset) if learned else preset, learned=learned)
        rgb_est = rgb_estimator if rgb_estimator is not None else estimator
        return {False: _setup("custom", estimator, cfg), True: _setup("custom", rgb_est, cfg)}
    if model is None:
        model = DEFAULT_MODEL or "dis"
    if model == "dis":
        setup = _dis(preset, config)
        return {False: setup, True: setup}
    if isinstance(model, str) and model in PRETRAINED:
        shipped = PRETRAINED[model]
        rgbd_est = make_estimator("network", path=shipped.path(False), precision=shipped.precision)
        rgbd = _setup(model, rgbd_est, config or shipped_schedule(model, preset, False))
        if shipped.rgb_file is None:
            return {False: rgbd, True: replace(_dis(preset, None), fallback=True)}
        rgb_est = make_estimator("network", path=shipped.path(True), precision=shipped.precision)
        return {False: rgbd, True: _setup(model, rgb_est, config or shipped_schedule(model, preset, True))}
    path = os.fspath(model)
    if not os.path.exists(path):
        what = f"Refiner: model {path!r} is neither 'dis', a shipped model ({', '.join(sorted(PRETRAINED))}) nor"
        if os.sep in path or path.endswith((".pth", ".pt")):
            raise FileNotFoundError(f"{what} an existing checkpoint file")
        raise ValueError(f"{what} a checkpoint file")
    est = make_estimator("network", path=path)
    setup = _setup("checkpoint", est, config or named_preset(_preset_for(est, preset), learned=True))
    return {False: setup, True: setup}


def _preset_for(estimator: Any, preset: str) -> str:
    # a checkpoint with the authors' conventions (their released files) runs their test.py schedule
    # unless another preset is asked for
    conventions = getattr(getattr(estimator, "config", None), "conventions", None)
    return "authors" if preset == "default" and conventions == "authors" else preset
