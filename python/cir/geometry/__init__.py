"""Rigid-body geometry: SE(3) maps and depth-augmented pinhole projection."""
from .projection import inverse_depth, lift, pixel_grid, project, project_jacobian, unproject, unproject_jacobian
from .se3 import (
    hat,
    pose_from_Rt,
    rotation_angle,
    se3_exp,
    se3_inv,
    se3_log,
    so3_exp,
    so3_log,
    transform_points,
    vee,
)

__all__ = [
    "hat", "vee", "so3_exp", "so3_log", "se3_exp", "se3_log", "se3_inv", "pose_from_Rt",
    "transform_points", "rotation_angle", "project", "project_jacobian", "unproject",
    "unproject_jacobian", "pixel_grid", "inverse_depth", "lift",
]
