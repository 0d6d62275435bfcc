"""The refinement schedules of the models cir ships (their weights: :mod:`cir.model.pretrained`).

Each shipped model names a :class:`~cir.refine.presets.Schedule` (a ``RefineConfig`` per mode) for
each preset it tunes; a preset it does not name is the learned preset of
:mod:`cir.refine.presets`. The figures behind these choices are in ``benchmarks/README.md``.
"""
from __future__ import annotations

from dataclasses import replace

from .presets import RefineConfig, Schedule, preset

# small-synth trained at 128 x 96; larger test crops measured better (AR 0.573 vs 0.551 at 160 x 120)
_SMALL_SYNTH_CROP = (192, 144)


def _small_synth(name: str, **fields) -> RefineConfig:
    return replace(preset(name, learned=True), crop_size=_SMALL_SYNTH_CROP, **fields).validate()


SHIPPED_SCHEDULES: dict[str, dict[str, Schedule]] = {
    "small-synth": {
        "fast": Schedule.both(_small_synth("fast", outer_loops=2, inner_loops=10, num_views=3)),
        # the fast path: 3 views in the first two loops and 7 in the last, which objects still moving
        # after the first two (3 mm over their last 3 steps) run; RGB keeps 7 views and every loop
        # (3 views lost 0.04 on seed 7)
        "default": Schedule(
            rgbd=_small_synth("default", outer_loops=3, inner_loops=10, num_views=(3, 3, 7), skip_mm=3.0,
                              skip_window=3),
            rgb=_small_synth("default", outer_loops=3, inner_loops=10, num_views=7),
        ),
        # the schedule picked on the seed-11 set (3 x 10 loops, 7 views), every outer loop
        "accurate": Schedule.both(_small_synth("accurate", outer_loops=3, inner_loops=10, num_views=7)),
    },
}


def shipped_schedule(model: str, name: str, rgb_only: bool) -> RefineConfig:
    """The schedule of a shipped model under preset ``name`` for one mode."""
    schedules = SHIPPED_SCHEDULES.get(model, {})
    if name not in schedules:
        return preset(name, learned=True)  # names the valid presets in its error
    return schedules[name].config_for(rgb_only)
