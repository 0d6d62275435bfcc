"""Refinement settings and the named presets that trade speed for accuracy."""
from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any, Iterable

DEFAULT_CROP_SIZE = (320, 240)  # (width, height): the authors' crops, used when the estimator has no size


def estimator_crop_size(estimator: Any) -> tuple[int, int] | None:
    """(width, height) the estimator's network was sized for (``estimator.config.crop_width/height``), or None."""
    cfg = getattr(estimator, "config", None)
    w, h = getattr(cfg, "crop_width", None), getattr(cfg, "crop_height", None)
    if isinstance(w, int) and isinstance(h, int) and not isinstance(w, bool) and not isinstance(h, bool):
        return (w, h)
    return None


@dataclass
class RefineConfig:
    """How the coupled iterative refiner runs.

    Attributes:
        outer_loops: re-crop and re-render rounds (the paper's test setting: 4).
        inner_loops: revise -> BD-PnP iterations per outer loop (paper: 40), or a tuple with one
            count per outer loop (e.g. ``(10, 6, 4)``).
        solver_steps: Gauss-Newton steps of BD-PnP per inner iteration (inference: 10).
        num_views: renders per object; None picks 7 for RGB-D and 13 for RGB. A tuple gives one
            count per outer loop (e.g. ``(7, 3, 1)``): later loops start closer to the pose and may
            need fewer views. The first views are always the estimate, then +-22.5 deg about x, y, z.
        crop_size: (width, height) of the object crops; None (default) takes the estimator's
            network size (``estimator.config.crop_width/crop_height``, e.g. 224 x 160 for ``small``)
            and otherwise the authors' 320 x 240 (DIS, oracle). See :meth:`crop_size_for`.
        stride: the correspondence grid is the crop subsampled by this factor (1/4).
        stop_mm: adaptive loops. An object stops its inner iterations once one moves no model
            point by more than this many millimetres, and its outer loops once a whole outer loop
            moved it less; None (default) runs every loop. It saves time per object when objects
            refine one at a time (``object_batch=1``); in a batch they stop together.
        skip_mm: adaptive outer loops. An object skips its remaining outer loops once the last
            ``skip_window`` inner iterations of an outer loop moved no model point by more than this
            many millimetres (their net motion: a learned update jitters by a few mm from step to
            step, so one step's motion rarely falls below a small ``stop_mm``). The loops it runs
            are those of the full schedule, to the bit; None (default) runs every outer loop.
        skip_fraction: the same skip with the limit a fraction of the object's diameter (0.02: 2 %)
            instead of millimetres: recall's error bounds scale with the diameter, and a large
            object's update jitters by more millimetres than a small one's. At most one of
            ``skip_mm`` and ``skip_fraction`` is set.
        skip_window: how many of an outer loop's last inner iterations ``skip_mm`` or
            ``skip_fraction`` measures (all of them in a loop with fewer).
        object_batch: how many objects of an image go through the loop together; None: all.
        parallel_batches: with several torch threads, a thread-safe estimator and renderer (the
            learned network, cir's renderer), the object batches refine side by side, one torch
            thread each, with the poses of a one-thread run; False splits each operation across
            the threads instead.
        coarse_loops: coarse-to-fine. The first this many outer loops revise correspondences
            with the ``coarse`` estimator instead of the refiner's own (0, default: none). DIS
            flow moves a rough pose most of the way at a fraction of a network's cost, so a
            learned model needs only its last loops; ``num_views`` and ``inner_loops`` tuples
            give each loop its own counts. The adaptive stops act on the fine loops only.
        coarse: the registered estimator of the coarse loops (``"dis"``).
    """

    outer_loops: int = 3
    inner_loops: int | tuple[int, ...] = 3
    solver_steps: int = 10
    num_views: int | tuple[int, ...] | None = None
    crop_size: tuple[int, int] | None = None
    early_crop_size: tuple[int, int] | None = None
    stride: int = 4
    stop_mm: float | None = None
    skip_mm: float | None = None
    skip_fraction: float | None = None
    skip_window: int = 3
    object_batch: int | None = None
    parallel_batches: bool = True
    coarse_loops: int = 0
    coarse: str = "dis"

    def crop_size_for(self, estimator: Any = None) -> tuple[int, int]:
        """(width, height) of the crops with this estimator: explicit, the network's, or 320 x 240."""
        if self.crop_size is not None:
            return tuple(self.crop_size)
        return estimator_crop_size(estimator) or DEFAULT_CROP_SIZE

    def views_for(self, rgb_only: bool) -> int | tuple[int, ...]:
        """``num_views`` as set (an int or one count per outer loop), or the mode's default."""
        return self.num_views if self.num_views is not None else (13 if rgb_only else 7)

    def crop_size_of_loop(self, outer: int) -> tuple[int, int]:
        """(width, height) of the crops of outer loop ``outer`` (0-based), with ``crop_size`` decided."""
        if self.crop_size is None:
            raise ValueError("RefineConfig.crop_size_of_loop: crop_size is None; decide it first (crop_size_for)")
        last = outer == self.outer_loops - 1
        return tuple(self.crop_size if last or self.early_crop_size is None else self.early_crop_size)

    def loops(self, rgb_only: bool) -> list[tuple[int, int]]:
        """(views, inner iterations) of each outer loop."""
        return list(zip(_per_loop(self.views_for(rgb_only), self.outer_loops),
                        _per_loop(self.inner_loops, self.outer_loops)))

    def split_loops(self, first: int) -> tuple["RefineConfig", "RefineConfig"]:
        """This schedule as two run one after the other: its first ``first`` outer loops and the rest.

        Per-loop tuples, ``coarse_loops`` and ``early_crop_size`` (every loop of the first part is an
        early loop) are divided between them. Only the pose passes from one
        to the other, so with ``skip_mm`` the second does not know how far the first's last loop moved.
        """
        if not (isinstance(first, int) and not isinstance(first, bool) and 1 <= first < self.outer_loops):
            raise ValueError(f"RefineConfig.split_loops: first must be an int in 1..{self.outer_loops - 1} "
                             f"(outer_loops={self.outer_loops}), got {first!r}")

        def part(lo: int, hi: int, **fields) -> "RefineConfig":
            cut = lambda v: tuple(v[lo:hi]) if isinstance(v, (tuple, list)) else v  # noqa: E731
            return replace(self, outer_loops=hi - lo, inner_loops=cut(self.inner_loops), num_views=cut(self.num_views),
                           coarse_loops=min(max(self.coarse_loops - lo, 0), hi - lo), **fields).validate()

        head = {} if self.early_crop_size is None else {"crop_size": self.early_crop_size, "early_crop_size": None}
        return part(0, first, **head), part(first, self.outer_loops)

    @property
    def total_inner_loops(self) -> int:
        return sum(_per_loop(self.inner_loops, self.outer_loops))

    def validate(self) -> "RefineConfig":
        for name in ("outer_loops", "solver_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"RefineConfig.{name} must be an int >= 1, got {value!r}")
        _check_per_loop("inner_loops", self.inner_loops, self.outer_loops, 1, None, allow_none=False)
        _check_per_loop("num_views", self.num_views, self.outer_loops, 1, 13, allow_none=True)
        for name in ("stop_mm", "skip_mm"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, (int, float)) and not isinstance(value, bool)
                                          and 0 < value < float("inf")):
                raise ValueError(f"RefineConfig.{name} must be None or a positive number of millimetres, got {value!r}")
        f = self.skip_fraction
        if f is not None and not (isinstance(f, (int, float)) and not isinstance(f, bool) and 0 < f < 1):
            raise ValueError(f"RefineConfig.skip_fraction must be None or a fraction of the diameter in (0, 1), "
                             f"got {f!r}")
        if f is not None and self.skip_mm is not None:
            raise ValueError(f"RefineConfig: set skip_mm ({self.skip_mm!r}) or skip_fraction ({f!r}), not both; "
                             f"e.g. configure(skip_mm=None, skip_fraction={f!r})")
        if not (isinstance(self.skip_window, int) and not isinstance(self.skip_window, bool) and self.skip_window >= 1):
            raise ValueError(f"RefineConfig.skip_window must be an int >= 1, got {self.skip_window!r}")
        if self.object_batch is not None and not (isinstance(self.object_batch, int)
                                                  and not isinstance(self.object_batch, bool) and self.object_batch >= 1):
            raise ValueError(f"RefineConfig.object_batch must be None or an int >= 1, got {self.object_batch!r}")
        if not isinstance(self.parallel_batches, bool):
            raise ValueError(f"RefineConfig.parallel_batches must be a bool, got {self.parallel_batches!r}")
        if not (isinstance(self.coarse_loops, int) and not isinstance(self.coarse_loops, bool)
                and 0 <= self.coarse_loops <= self.outer_loops):
            raise ValueError(f"RefineConfig.coarse_loops must be an int in 0..outer_loops ({self.outer_loops}), "
                             f"got {self.coarse_loops!r}")
        if not isinstance(self.coarse, str) or not self.coarse:
            raise ValueError(f"RefineConfig.coarse must be an estimator name such as 'dis', got {self.coarse!r}")
        for name in ("crop_size", "early_crop_size"):
            self._check_size(name)
        return self

    def _check_size(self, name: str) -> None:
        size = getattr(self, name)
        if size is None:
            return
        if not (isinstance(size, (tuple, list)) and len(size) == 2
                and all(isinstance(v, int) and not isinstance(v, bool) for v in size)):
            raise ValueError(f"RefineConfig.{name} must be None or (width, height) ints, got {size!r}")
        w, h = size
        if w % self.stride or h % self.stride or w < 4 * self.stride or h < 4 * self.stride:
            raise ValueError(f"RefineConfig.{name} {size} must be multiples of stride {self.stride}")


@dataclass(frozen=True)
class Schedule:
    """How a shipped model refines under one preset: a :class:`RefineConfig` per mode."""

    rgbd: RefineConfig
    rgb: RefineConfig

    @classmethod
    def both(cls, config: RefineConfig) -> "Schedule":
        """The same schedule with and without depth."""
        return cls(rgbd=config, rgb=config)

    def config_for(self, rgb_only: bool) -> RefineConfig:
        return self.rgb if rgb_only else self.rgbd


FIELD_NAMES = tuple(f.name for f in fields(RefineConfig))


def parse_value(text: str) -> Any:
    """A schedule value written as text: ``none``, ``true``/``false``, ``3x3x7`` or ``192x144`` (a
    tuple), an int or a float; anything else stays text (``coarse=dis``)."""
    text = text.strip()
    if text.lower() == "none":
        return None
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    try:
        if "x" in text:
            return tuple(int(v) for v in text.split("x"))
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def parse_overrides(items: Iterable[str], what: str = "--set") -> dict[str, Any]:
    """``["num_views=3", "inner_loops=3x10"]`` -> RefineConfig fields; ValueError naming the bad item."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"{what} {item!r}: expected FIELD=VALUE (e.g. num_views=3)")
        if key not in FIELD_NAMES:
            raise ValueError(f"{what} {item!r}: {key!r} is not a refinement setting; the settings are "
                             f"{', '.join(FIELD_NAMES)}")
        out[key] = parse_value(value)
    return out


def fit_per_loop(value: Any, outer_loops: int) -> Any:
    """A per-loop tuple (``num_views``, ``inner_loops``) for another number of outer loops: the last
    entry stays the last loop's, the others come from the start (repeating the one before the last);
    an int or None is returned as it is."""
    if not isinstance(value, (tuple, list)) or len(value) == outer_loops:
        return value
    value = tuple(value)
    if outer_loops <= len(value):
        return value[:outer_loops - 1] + value[-1:]
    filler = value[-2] if len(value) > 1 else value[-1]
    return value[:-1] + (filler,) * (outer_loops - len(value)) + value[-1:]


def _per_loop(value: int | tuple[int, ...], outer_loops: int) -> tuple[int, ...]:
    return tuple(value) if isinstance(value, (tuple, list)) else (value,) * outer_loops


def _check_per_loop(name: str, value: Any, outer_loops: int, lo: int, hi: int | None, *, allow_none: bool) -> None:
    """An int in [lo, hi], or a tuple of them with one entry per outer loop (None when allowed)."""
    if value is None and allow_none:
        return
    is_count = lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= lo and (hi is None or v <= hi)  # noqa: E731
    allowed = f"an int >= {lo}" if hi is None else f"an int in {lo}..{hi}"
    if isinstance(value, (tuple, list)):
        if len(value) != outer_loops or not all(is_count(v) for v in value):
            raise ValueError(f"RefineConfig.{name} must be {allowed} or a tuple of them, one per outer loop "
                             f"(outer_loops={outer_loops}), got {value!r}")
    elif not is_count(value):
        raise ValueError(f"RefineConfig.{name} must be {'None, ' if allow_none else ''}{allowed} or a tuple of them "
                         f"(one per outer loop), got {value!r}")


# DIS flow is fixed within an outer loop (inner iterations only re-weight), so it
# needs fewer inner iterations than the learned update, which revises every time.
# DIS also uses 7 views in RGB mode: flow to the +-45 deg renders rarely matches, and
# on the synthetic benchmark 7 views gave a higher RGB recall than 13 in less time.
_PRESETS = {
    "dis": {
        "fast": RefineConfig(outer_loops=2, inner_loops=2, num_views=7),
        "default": RefineConfig(outer_loops=3, inner_loops=3, num_views=7),
        # more loops did not help DIS on the synthetic benchmark (5x4: AR 0.579 vs 0.625 for 3x3);
        # full-resolution flow did (0.644), see DIS_OPTIONS
        "accurate": RefineConfig(outer_loops=3, inner_loops=3, num_views=7),
    },
    # Learned models refine one object at a time: on the CPU a batch of objects is slower per object
    # (the 14 maps of one object's update fit the caches, 84 for six objects do not: 1.7x measured,
    # benchmarks/profile_refine.py). A GPU user may set object_batch=None.
    "learned": {
        "fast": RefineConfig(outer_loops=2, inner_loops=10, object_batch=1),
        "default": RefineConfig(outer_loops=4, inner_loops=40, object_batch=1),  # the paper's test setting
        "accurate": RefineConfig(outer_loops=6, inner_loops=40, object_batch=1),  # more outer loops: the paper's trade
        # the authors' test.py for their released checkpoints: 4 outer x 40 inner, 10 solver steps
        # (their RGB solver takes one per inner iteration: the network's conventions say so), 320 x 240
        # crops, 7 views (RGB-D) or 13 (RGB) at +-22.5 and +-45 deg. Picked for checkpoints with the
        # authors' conventions (cir.refine.estimators.resolve_model).
        "authors": RefineConfig(outer_loops=4, inner_loops=40, solver_steps=10, num_views=None, crop_size=(320, 240),
                                object_batch=1),
    },
}

PRESET_NAMES = ("fast", "default", "accurate", "authors")

# DisEstimator keyword arguments per preset (``Refiner(model="dis", preset=...)``)
DIS_OPTIONS: dict[str, dict] = {"fast": {}, "default": {}, "accurate": {"finest_scale": 0}}


def preset(name: str = "default", *, learned: bool = False, **overrides) -> RefineConfig:
    """The named preset (``fast``, ``default``, ``accurate``; learned also ``authors``), with keyword overrides."""
    table = _PRESETS["learned" if learned else "dis"]
    if name == "authors" and not learned:
        raise ValueError("preset 'authors' is the authors' schedule for learned models (their checkpoints), not DIS")
    if name not in table:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(PRESET_NAMES)}")
    return replace(table[name], **overrides).validate()
