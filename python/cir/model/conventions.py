"""Inner-loop conventions a network's weights were trained with.

A network is only right inside the loop it was trained in: the layout of the
residual it reads, the induced correspondences of pixels without depth, how its
weights are masked, the solver it feeds. Two profiles exist:

* ``"cir"``: the loop cir's own networks (e.g. ``small-synth``) are trained in.
* ``"authors"``: the authors' ``RaftSe3.forward`` (princeton-vl/Coupled-Iterative-Refinement),
  for their released checkpoints. cir reproduces it iteration by iteration
  (tests/test_authors_reference.py): grid intrinsics K/4 on the [1::4, 1::4] grid;
  the residual reshaped raw into the flow encoder; depths clamped at 1e-3 and every
  pixel projected (Z clamped at 0.01); weights masked by sampling the full-resolution
  masks at 4x the target; source pixels valid only beyond 0.2 m; in RGB one solver
  step per inner iteration, the re-rendered image depth as state (depth planes,
  target inverse depth, validity), and the pose block damped before the Schur
  complement.

The profile is a field of :class:`~cir.model.config.NetworkConfig`, saved with the
network; files without a config (the authors') get ``"authors"``.
"""
from __future__ import annotations

from dataclasses import dataclass

CONVENTIONS = ("cir", "authors")


@dataclass(frozen=True)
class Conventions:
    name: str
    grid_offset: int  # grid intrinsics (c - offset) / 4; the grid itself is always [1::4, 1::4]
    raw_residual: bool  # (P, H, W, 3) residual reshaped to (P, 3, H, W) without a permute
    clamp_missing_depth: float  # > 0: missing depths clamped to this and projected like any pixel
    project_min_z: float  # Z clamp of that projection
    min_depth: float  # metres: source and projected points nearer than this carry no weight (0: solver default)
    fullres_masks: bool  # weights masked by the full-resolution masks sampled at stride x target
    rgb_solver_steps: int  # RGB: solver steps per inner iteration (0: the loop's solver_steps)
    image_depth_state: bool  # RGB: the re-rendered crop depth refreshes depth planes, target depth, validity
    damp_before_schur: bool  # RGB: damp the pose block before eliminating the crop depths


PROFILES = {
    "cir": Conventions("cir", grid_offset=1, raw_residual=False, clamp_missing_depth=0.0, project_min_z=0.0,
                       min_depth=0.0, fullres_masks=False, rgb_solver_steps=0, image_depth_state=False,
                       damp_before_schur=False),
    "authors": Conventions("authors", grid_offset=0, raw_residual=True, clamp_missing_depth=1e-3,
                           project_min_z=0.01, min_depth=0.2, fullres_masks=True, rgb_solver_steps=1,
                           image_depth_state=True, damp_before_schur=True),
}


def conventions_of(obj) -> Conventions:
    """The profile of a name, a NetworkConfig, a network or an estimator (anything else: ``"cir"``)."""
    if isinstance(obj, str):
        if obj not in PROFILES:
            raise ValueError(f"conventions must be one of {CONVENTIONS}, got {obj!r}")
        return PROFILES[obj]
    for attr in ("conventions", "config", "network"):
        inner = getattr(obj, attr, None)
        if inner is None:
            continue
        if attr == "conventions" and isinstance(inner, str):
            return conventions_of(inner)
        if attr != "conventions":
            return conventions_of(inner)
    return PROFILES["cir"]
