"""The public entry point: ``cir.Refiner``.

Example::

    import cir
    ref = cir.Refiner()        # the shipped small-synth model; Refiner(flow="dis") or .from_pretrained(path)
    objects = cir.Objects.from_bop_models("models/")
    out = ref.refine(rgb, depth, K, obj_ids, init_poses, objects=objects)  # depth None -> RGB mode
    out.poses, out.scores, out.timings
"""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field, replace
from typing import Any, Sequence

import numpy as np
import torch

from .loop import refine_objects
from .presets import RefineConfig, preset as _named_preset
from .validate import check_depth, check_K, check_rgb, pose_problem


@dataclass
class ConfidenceMaps:
    """The last inner iteration's confidence maps of a learned model for the M objects of an image.

    Each map lies on the 1/4-resolution grid of the object's last crop: grid cell (i, j) is crop pixel
    (offset + stride * j, offset + stride * i), and crop box ``boxes[m]`` (x1, y1, x2, y2, image pixels)
    was resampled to ``crop_size``. See :func:`cir.refine.viz.paste_on_image`.
    """

    i2r: np.ndarray  # (M, N, H4, W4) image -> render k weights, on the crop's grid (what a heat map shows)
    r2i: np.ndarray  # (M, N, H4, W4) render k -> image weights, on render k's grid
    boxes: np.ndarray  # (M, 4) last crop boxes in image pixels
    crop_size: tuple[int, int]  # (width, height)
    stride: int = 4
    offset: int = 1  # grid offset in crop pixels (views.GRID_OFFSET)


@dataclass
class RefineOutput:
    """Result of :meth:`Refiner.refine` for the M objects of one image."""

    poses: np.ndarray  # (M, 4, 4) refined object-to-camera poses, metres
    scores: np.ndarray  # (M,) confidence in [0, 1]: mean weight the last iteration gave the object's pixels
    timings: dict[str, float]  # seconds per stage (crop, render, flow, solve) and total, for the image
    history: list[np.ndarray] = field(default_factory=list)  # (M, 4, 4) poses after each outer loop
    extras: dict[str, Any] | None = None  # the estimator's last extras (e.g. confidence maps)
    confidence: ConfidenceMaps | None = None  # last iteration's maps, only from a learned model


class Refiner:
    """Coupled iterative refinement of 6D object poses.

    Args:
        flow: None (default): the shipped learned model ``small-synth`` (an RGB-D and an
            RGB network, picked by whether an image has depth; a shipped model without an RGB
            network hands images without depth to DIS flow, with one warning); ``"dis"``:
            training-free OpenCV DIS flow. Other models: :meth:`from_pretrained`.
        objects: default :class:`cir.Objects` (or ``{obj_id: ObjectModel}``) for :meth:`refine`.
        preset: ``"fast"``, ``"default"`` or ``"accurate"``.
        config: a full :class:`RefineConfig` (overrides ``preset``).
        estimator: any ``CorrespondenceEstimator`` (overrides ``flow``).
        rgb_estimator: used instead of ``estimator`` for images without depth (a learned
            model may come as an RGB-D and an RGB network).
        threads: torch CPU threads, set process-wide (None: leave as is). On a machine whose
            cores are busy with other work, 1 can be far faster (measured ~10x per object on the
            shared 2-core development machine: OpenMP threads spin-wait between the small ops).
    """

    def __init__(self, flow: str | None = None, *, objects: Any = None, preset: str = "default",
                 config: RefineConfig | None = None, estimator: Any = None, rgb_estimator: Any = None,
                 threads: int | None = None):
        if estimator is None and flow is None:
            from ..model.pretrained import DEFAULT_MODEL, get_pretrained, load_estimators

            if DEFAULT_MODEL is None:
                flow = "dis"
            else:
                estimator, rgb_estimator = load_estimators(DEFAULT_MODEL)
                config = config or _pretrained_preset(get_pretrained(DEFAULT_MODEL), preset)
                flow = DEFAULT_MODEL
        learned = estimator is not None and flow != "dis"
        if estimator is None:
            if flow != "dis":
                raise ValueError(f"Refiner: unknown flow {flow!r}; use flow='dis' or Refiner.from_pretrained(path)")
            from .dis import DisEstimator
            from .presets import DIS_OPTIONS

            estimator = DisEstimator(**DIS_OPTIONS.get(preset, {}))
        self.estimator = estimator
        self.rgb_estimator = rgb_estimator
        self.flow = flow
        cfg = config or _preset(preset, learned)
        # crop at the network's size (small: 224 x 160) unless the config names one; DIS: 320 x 240
        self.config = replace(cfg, crop_size=cfg.crop_size_for(estimator)).validate()
        self.objects = objects
        self._renderers: dict[int, tuple[Any, Any]] = {}
        self._rgb_fallback: Refiner | None = None
        self._warned_rgb = False
        if rgb_estimator is None and getattr(getattr(estimator, "config", None), "rgb_only", None) is False \
                and flow in _pretrained_names():
            # a shipped RGB-D-only model: RGB images are refined with DIS flow instead
            self._rgb_fallback = Refiner(flow="dis", objects=objects, preset=preset)
        if threads is not None:
            torch.set_num_threads(int(threads))

    def for_mode(self, rgb_only: bool) -> "Refiner":
        """The refiner that handles images without (``rgb_only=True``) or with depth: this one, or
        for RGB its DIS fallback when the shipped model has no RGB network."""
        return self._rgb_fallback if rgb_only and self._rgb_fallback is not None else self

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike = "small-synth", *, preset: str = "default",
                        **kwargs: Any) -> "Refiner":
        """A refiner with a learned correspondence network: a shipped model by name
        (``"small-synth"``, see :mod:`cir.model.pretrained`) or a checkpoint file."""
        from ..model.pretrained import PRETRAINED

        if isinstance(path, str) and path in PRETRAINED:
            from ..model.pretrained import load_estimators

            rgbd, rgb = load_estimators(path)
            config = kwargs.pop("config", None) or _pretrained_preset(PRETRAINED[path], preset)
            return cls(flow=path, estimator=rgbd, rgb_estimator=rgb, config=config, **kwargs)
        try:
            from ..model import NetworkEstimator  # provided by cir.model
        except ImportError as err:
            raise RuntimeError(f"Refiner.from_pretrained: the learned model (cir.model.NetworkEstimator) is not "
                               f"available in this installation ({err}); use Refiner(flow='dis')") from None
        if not os.path.exists(os.fspath(path)):
            raise FileNotFoundError(f"Refiner.from_pretrained: {os.fspath(path)!r} is neither a checkpoint file nor a "
                                    f"shipped model ({', '.join(sorted(PRETRAINED))})")
        est = NetworkEstimator.from_checkpoint(path)
        return cls(flow="learned", estimator=est, preset=preset, **kwargs)

    def _renderer(self, objects: Any):
        key = id(objects)
        if key not in self._renderers:
            from ..render import Renderer

            w, h = self.config.crop_size
            self._renderers[key] = (objects, Renderer(dict(objects), w, h))  # keep objects alive with its key
        return self._renderers[key][1]

    def refine(self, rgb: Any, depth: Any, K: Any, obj_ids: Sequence[int], init_poses: Any, *,
               objects: Any = None, check_depth: bool = True) -> RefineOutput:
        """Refine the poses of M objects seen in one image.

        Args:
            rgb: (H, W, 3) uint8 or float in [0, 1].
            depth: (H, W) metres (0 = missing), or None to refine from RGB only.
            K: (3, 3) intrinsics, OpenCV convention (pixel centres at integers).
            obj_ids: M object ids, keys of ``objects``.
            init_poses: (M, 4, 4) initial object-to-camera poses, metres.
            objects: the models (default: the refiner's ``objects``).
            check_depth: refuse depth that disagrees with the initial poses by more than a factor
                ~3 on most of an object's pixels (depth in the wrong units); False skips the check.

        Raises ``ValueError`` naming the first bad input (and the object index for poses). Warns
        about objects more than ~100 diameters from the camera.
        """
        from . import validate as _validate  # the module: the argument check_depth hides its function
        objects = objects if objects is not None else self.objects
        if objects is None:
            raise ValueError("Refiner.refine: no objects; pass objects=cir.Objects.from_bop_models(...) here or to Refiner(...)")
        img = check_rgb(rgb)
        size = img.shape[:2]
        Kn = check_K(K, size)
        d = None if depth is None else _validate.check_depth(depth, size)
        obj_ids = [int(o) for o in obj_ids]
        poses = np.asarray(init_poses.detach().cpu().numpy() if hasattr(init_poses, "detach") else init_poses, dtype=np.float64)
        if poses.shape == (4, 4) and len(obj_ids) == 1:
            poses = poses[None]
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) != len(obj_ids):
            raise ValueError(f"init_poses: expected ({len(obj_ids)}, 4, 4) for {len(obj_ids)} obj_ids, got {poses.shape}")
        if not obj_ids:
            return RefineOutput(np.zeros((0, 4, 4)), np.zeros(0), {"total": 0.0})
        for i, o in enumerate(obj_ids):
            if o not in objects:
                raise ValueError(f"obj_ids[{i}] = {o} is not among the objects {sorted(objects)}")
            problem = pose_problem(poses[i], Kn, size, np.asarray(objects[o].points, np.float64))
            if problem:
                raise ValueError(f"init_poses[{i}] (obj_id {o}): {problem}")
            if d is not None and check_depth:
                problem = _validate.depth_units_problem(d, poses[i], Kn, np.asarray(objects[o].points, np.float64))
                if problem:
                    raise ValueError(f"init_poses[{i}] (obj_id {o}): {problem} (or pass check_depth=False)")
            far = _validate.far_object_warning(poses[i], float(getattr(objects[o], "diameter", 0.0)))
            if far:
                warnings.warn(f"init_poses[{i}] (obj_id {o}): {far}", stacklevel=2)
        if d is None and self._rgb_fallback is not None:
            if not self._warned_rgb:
                warnings.warn(f"Refiner: {self.flow} has no RGB network; refining images without depth with DIS flow",
                              stacklevel=2)
                self._warned_rgb = True
            return self._rgb_fallback.refine(rgb, None, K, obj_ids, init_poses, objects=objects)
        renderer = self._renderer(objects)
        estimator = self.rgb_estimator if d is None and self.rgb_estimator is not None else self.estimator
        n_pts = min(len(objects[o].points) for o in obj_ids)
        points = torch.stack([torch.as_tensor(np.asarray(objects[o].points[:n_pts], np.float64)) for o in obj_ids])
        with torch.no_grad():  # inference: no graph through the renders and solver steps
            res = refine_objects(
                torch.from_numpy(img).permute(2, 0, 1).contiguous(),
                None if d is None else torch.from_numpy(d),
                torch.from_numpy(Kn), obj_ids, points, torch.from_numpy(poses), renderer, estimator, self.config,
            )
        confidence = None
        if res.confidence is not None:
            from .views import GRID_OFFSET

            confidence = ConfidenceMaps(i2r=res.confidence["i2r"].numpy(), r2i=res.confidence["r2i"].numpy(),
                                        boxes=res.boxes.detach().cpu().numpy().astype(np.float64),
                                        crop_size=tuple(res.crop_size), stride=self.config.stride, offset=GRID_OFFSET)
        return RefineOutput(res.poses.numpy(), res.scores.numpy().astype(np.float64), res.timings,
                            [h.numpy() for h in res.history], res.extras, confidence)


def _pretrained_names() -> tuple[str, ...]:
    from ..model.pretrained import PRETRAINED

    return tuple(PRETRAINED)


def _preset(name: str, learned: bool) -> RefineConfig:
    return _named_preset(name, learned=learned)


def _pretrained_preset(model: Any, name: str) -> RefineConfig:
    """A learned preset with the shipped model's own (outer, inner) loops."""
    if name not in model.schedules:
        return _named_preset(name, learned=True)  # names the valid presets in its error
    outer, inner = model.schedules[name]
    return _named_preset(name, learned=True, outer_loops=outer, inner_loops=inner, crop_size=model.crop_size)
