"""The public entry point: ``cir.Refiner``.

Example::

    import cir
    ref = cir.Refiner()        # the shipped small-synth model; Refiner(model="dis") or Refiner(model=path)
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

from ..data.objects import stacked_points
from .estimators import ModeSetup, resolve_model
from .loop import refine_objects
from .presets import FIELD_NAMES, RefineConfig, fit_per_loop
from .views import GRID_OFFSET
from . import validate as _validate  # the module: refine's argument check_depth hides its function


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
    stalled: np.ndarray | None = None  # (M,) bool: BD-PnP met a singular or empty system (the pose kept its value)
    iterations: np.ndarray | None = None  # (M,) inner iterations each object ran (fewer with RefineConfig.stop_mm)


class Refiner:
    """Coupled iterative refinement of 6D object poses.

    Args:
        model: None (default): the shipped learned model ``small-synth`` (an RGB-D and an RGB
            network, picked by whether an image has depth); ``"dis"``: training-free OpenCV DIS
            flow; another shipped model's name or a checkpoint file (cir's or the authors'). A
            shipped model without an RGB network hands images without depth to DIS flow, with
            one warning.
        objects: default :class:`cir.Objects` (or ``{obj_id: ObjectModel}``) for :meth:`refine`.
        preset: ``"fast"``, ``"default"`` or ``"accurate"``.
        config: a full :class:`RefineConfig` (overrides ``preset``).
        estimator: any ``CorrespondenceEstimator`` (overrides ``model``).
        rgb_estimator: used instead of ``estimator`` for images without depth (a learned
            model may come as an RGB-D and an RGB network).
        threads: torch CPU threads, set process-wide (None: leave as is). On a machine whose
            cores are busy with other work, 1 can be far faster (measured ~10x per object on the
            shared 2-core development machine: OpenMP threads spin-wait between the small ops).
        precision: the learned networks' convolution precision at CPU inference, ``"float32"``,
            ``"bfloat16"``, ``"mixed"`` (bfloat16 but the feature encoder) or ``"auto"`` (mixed where
            the CPU has bfloat16 instructions); see :class:`cir.model.NetworkEstimator`. None
            (default): each network's own setting ("auto" for the shipped model, float32 for a
            checkpoint). DIS flow has no network and ignores it.
        flow: deprecated spelling of ``model`` (``flow="dis"``).
    """

    def __init__(self, model: str | os.PathLike | None = None, *, objects: Any = None, preset: str = "default",
                 config: RefineConfig | None = None, estimator: Any = None, rgb_estimator: Any = None,
                 threads: int | None = None, precision: str | None = None, flow: str | None = None):
        if flow is not None:
            warnings.warn("Refiner(flow=...) is deprecated; use Refiner(model=...)", DeprecationWarning, stacklevel=2)
            if model is not None and model != flow:
                raise ValueError(f"Refiner: model={model!r} and flow={flow!r} disagree; pass model only")
            model = None if flow == "learned" else flow
        if model is not None and not isinstance(model, (str, os.PathLike)):
            raise TypeError(f"Refiner: model must be a name or a path, got {type(model).__name__}")
        self._modes = resolve_model(model, preset=preset, config=config, estimator=estimator,
                                    rgb_estimator=rgb_estimator)
        if precision is not None:
            self.set_precision(precision)
        self.objects = objects
        self._renderers: dict[int, tuple[Any, Any]] = {}
        self._warned_rgb = False
        if threads is not None:
            torch.set_num_threads(int(threads))

    def setup(self, rgb_only: bool) -> ModeSetup:
        """What refines images without (``rgb_only=True``) or with depth: estimator, schedule, name."""
        return self._modes[bool(rgb_only)]

    @property
    def name(self) -> str:
        """The model's name: ``"dis"``, a shipped model's, ``"checkpoint"`` or ``"custom"``."""
        return self._modes[False].name

    @property
    def config(self) -> RefineConfig:
        """The RGB-D schedule (see :meth:`setup` for RGB)."""
        return self._modes[False].config

    @property
    def estimator(self) -> Any:
        return self._modes[False].estimator

    def set_precision(self, precision: str) -> "Refiner":
        """The learned networks' convolution precision in every mode (see ``precision``); returns self."""
        from ..model.estimator import check_precision

        check_precision(precision, owner="Refiner")
        for setup in self._modes.values():
            if hasattr(setup.estimator, "precision"):
                setup.estimator.precision = precision
        return self

    def copy(self) -> "Refiner":
        """A refiner sharing this one's networks and renderers whose schedule :meth:`configure`
        changes on its own (a tracker's cheap per-frame schedule beside an estimator's full one)."""
        import copy

        other = copy.copy(self)
        other._modes = dict(self._modes)
        return other

    def configure(self, mode: str | None = None, **changes: Any) -> "Refiner":
        """Change :class:`RefineConfig` fields (e.g. ``num_views=7``); returns self.

        ``mode``: ``"rgbd"`` or ``"rgb"`` changes that mode's schedule only; None (default) both. A
        new ``outer_loops`` refits the per-loop tuples it is not given (``num_views=(3, 3, 7)``
        becomes ``(3, 7)`` for two loops: the last loop keeps its count). An unknown field or a bad
        value is a ValueError naming it.
        """
        if mode not in (None, "rgbd", "rgb"):
            raise ValueError(f"Refiner.configure: mode must be 'rgbd', 'rgb' or None (both), got {mode!r}")
        unknown = sorted(set(changes) - set(FIELD_NAMES))
        if unknown:
            raise ValueError(f"Refiner.configure: {', '.join(map(repr, unknown))} is not a refinement setting; "
                             f"the settings are {', '.join(FIELD_NAMES)}")
        for rgb_only, setup in self._modes.items():
            if mode is not None and rgb_only != (mode == "rgb"):
                continue
            fitted = {}
            n = changes.get("outer_loops")
            if isinstance(n, int) and not isinstance(n, bool) and n >= 1:
                fitted = {k: fit_per_loop(getattr(setup.config, k), n)
                          for k in ("num_views", "inner_loops") if k not in changes}
            self._modes[rgb_only] = setup.with_config(replace(setup.config, **(fitted | changes)))
        return self

    def split(self, first: int = 1) -> tuple["Refiner", "Refiner"]:
        """Two refiners sharing this one's networks: its first ``first`` outer loops and the rest, in
        every mode (:meth:`RefineConfig.split_loops`). Refining with one and then the other from its
        poses is refining with this one, so a caller can stop some objects in between."""
        head, tail = self.copy(), self.copy()
        for rgb_only, setup in self._modes.items():
            h, t = setup.config.split_loops(first)
            head._modes[rgb_only], tail._modes[rgb_only] = setup.with_config(h), setup.with_config(t)
        return head, tail

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike = "small-synth", *, preset: str = "default",
                        **kwargs: Any) -> "Refiner":
        """A refiner with a learned correspondence network: a shipped model by name
        (``"small-synth"``, see :mod:`cir.model.pretrained`) or a checkpoint file."""
        return cls(model=path, preset=preset, **kwargs)

    def renderer_for(self, objects: Any):
        """The renderer this refiner draws ``objects`` with (made once per objects collection)."""
        key = id(objects)
        if key not in self._renderers:
            from ..render import Renderer

            w, h = self.config.crop_size  # a default only: every render names its size
            self._renderers[key] = (objects, Renderer(dict(objects), w, h))  # keep objects alive with its key
        return self._renderers[key][1]

    def refine(self, rgb: Any, depth: Any, K: Any, obj_ids: Sequence[int], init_poses: Any, *,
               objects: Any = None, check_depth: bool = True, masks: Any = None) -> RefineOutput:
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
            masks: optional (M, H, W) masks of the objects in the image (bool or 0/1), from a
                detector or the user. With depth they are the crops' object masks (as the
                authors' test.py uses its detector's); without depth too for a network of the
                authors' conventions. None (default): no mask, the behaviour without one.

        Raises ``ValueError`` naming the first bad input (and the object index for poses). Warns
        about objects more than ~100 diameters from the camera.
        """
        if (objects if objects is not None else self.objects) is None:
            raise ValueError("Refiner.refine: no objects; pass objects=cir.Objects.from_bop_models(...) here or to Refiner(...)")
        return self.refine_checked(_validate.check_image(rgb, depth, K), obj_ids, init_poses, objects=objects,
                                   check_depth=check_depth, masks=masks)

    def refine_checked(self, image: "_validate.CheckedImage", obj_ids: Sequence[int], init_poses: Any, *,
                       objects: Any = None, check_depth: bool = True, masks: Any = None,
                       poses_checked: bool = False) -> RefineOutput:
        """:meth:`refine` of an image already checked by :func:`cir.refine.validate.check_image`.

        ``poses_checked``: the caller has found no :func:`~cir.refine.validate.pose_problem` in
        ``init_poses`` (the estimator filters its hypotheses so); their checks and far-object
        warnings are skipped. Everything else is checked as :meth:`refine` does.
        """
        objects = objects if objects is not None else self.objects
        if objects is None:
            raise ValueError("Refiner.refine: no objects; pass objects=cir.Objects.from_bop_models(...) here or to Refiner(...)")
        img, d, Kn, size = image.rgb, image.depth, image.K, image.size
        obj_ids = [int(o) for o in obj_ids]
        poses = np.asarray(init_poses.detach().cpu().numpy() if hasattr(init_poses, "detach") else init_poses, dtype=np.float64)
        if poses.shape == (4, 4) and len(obj_ids) == 1:
            poses = poses[None]
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) != len(obj_ids):
            raise ValueError(f"init_poses: expected ({len(obj_ids)}, 4, 4) for {len(obj_ids)} obj_ids, got {poses.shape}")
        if not obj_ids:
            return RefineOutput(np.zeros((0, 4, 4)), np.zeros(0), {"total": 0.0}, stalled=np.zeros(0, bool),
                                iterations=np.zeros(0, np.int64))
        for i, o in enumerate(obj_ids):
            if o not in objects:
                raise ValueError(f"obj_ids[{i}] = {o} is not among the objects {sorted(objects)}")
            if poses_checked:
                continue
            problem = _validate.pose_problem(poses[i], Kn, size, np.asarray(objects[o].points, np.float64))
            if problem:
                raise ValueError(f"init_poses[{i}] (obj_id {o}): {problem}")
            far = _validate.far_object_warning(poses[i], float(getattr(objects[o], "diameter", 0.0)))
            if far:
                warnings.warn(f"init_poses[{i}] (obj_id {o}): {far}", stacklevel=2)
        if d is not None and check_depth:
            problem = _validate.image_depth_units_problem(
                d, list(poses), Kn, [np.asarray(objects[o].points, np.float64) for o in obj_ids])
            if problem:
                raise ValueError(f"depth: {problem}; it disagrees with every one of the {len(obj_ids)} initial "
                                 "pose(s) (or pass check_depth=False)")
        mask_t = None
        if masks is not None:
            m = np.asarray(masks.detach().cpu().numpy() if hasattr(masks, "detach") else masks)
            if m.shape == size and len(obj_ids) == 1:
                m = m[None]
            if m.shape != (len(obj_ids), *size):
                raise ValueError(f"masks: expected ({len(obj_ids)}, {size[0]}, {size[1]}) for {len(obj_ids)} obj_ids "
                                 f"on a {size[0]}x{size[1]} image, got {m.shape}")
            mask_t = torch.from_numpy(m.astype(bool))
        setup = self.setup(d is None)
        if setup.fallback and not self._warned_rgb:
            warnings.warn(f"Refiner: {self.name} has no RGB network; refining images without depth with DIS flow",
                          stacklevel=2)
            self._warned_rgb = True
        renderer = self.renderer_for(objects)
        points = torch.from_numpy(stacked_points(objects, obj_ids))
        with torch.no_grad():  # inference: no graph through the renders and solver steps
            res = refine_objects(
                torch.from_numpy(img).permute(2, 0, 1).contiguous(),
                None if d is None else torch.from_numpy(d),
                torch.from_numpy(Kn), obj_ids, points, torch.from_numpy(poses), renderer, setup.estimator, setup.config,
                masks=mask_t, coarse_estimator=setup.coarse,
            )
        confidence = None
        if res.confidence is not None:
            confidence = ConfidenceMaps(i2r=res.confidence["i2r"].numpy(), r2i=res.confidence["r2i"].numpy(),
                                        boxes=res.boxes.detach().cpu().numpy().astype(np.float64),
                                        crop_size=tuple(res.crop_size), stride=setup.config.stride, offset=GRID_OFFSET)
        return RefineOutput(res.poses.numpy(), res.scores.numpy().astype(np.float64), res.timings,
                            [h.numpy() for h in res.history], res.extras, confidence, res.stalled.numpy(),
                            res.iterations.numpy())
