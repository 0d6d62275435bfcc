"""Rigid-body geometry: SE(3) maps and depth-augmented pinhole projection.

The torch functions load on first use, so that numpy-only users of the package (the symmetries
of :mod:`cir.geometry.symmetry`, read by ``cir synth``) do not import torch.
"""
_EXPORTS = {
    "projection": ("inverse_depth", "lift", "pixel_grid", "project", "project_jacobian", "unproject",
                   "unproject_jacobian"),
    "se3": ("hat", "pose_from_Rt", "rotation_angle", "se3_exp", "se3_inv", "se3_log", "so3_exp", "so3_log",
            "transform_points", "vee"),
}
_OWNER = {name: module for module, names in _EXPORTS.items() for name in names}


def __getattr__(name: str):
    if name in _OWNER:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_OWNER[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "hat", "vee", "so3_exp", "so3_log", "se3_exp", "se3_log", "se3_inv", "pose_from_Rt",
    "transform_points", "rotation_angle", "project", "project_jacobian", "unproject",
    "unproject_jacobian", "pixel_grid", "inverse_depth", "lift",
]


def __dir__() -> list[str]:
    return sorted(__all__)
