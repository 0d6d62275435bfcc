"""Pose estimates in the BOP results CSV format.

One line per estimate: ``scene_id,im_id,obj_id,score,R,t,time`` where R is the
row-major rotation (9 numbers) and t the translation in mm (3 numbers), both
space-separated inside their field, and time the seconds spent on the whole
image (-1 when unknown). Inside cir poses are 4x4 matrices in metres.
"""
from __future__ import annotations

import os
from decimal import Decimal, InvalidOperation
from dataclasses import dataclass
from typing import Iterable

import numpy as np

HEADER = "scene_id,im_id,obj_id,score,R,t,time"


@dataclass
class PoseEstimate:
    """One estimated pose of one object in one image."""

    scene_id: int
    im_id: int
    obj_id: int
    pose: np.ndarray  # 4x4 object-to-camera, metres
    score: float = 1.0
    time: float = -1.0  # seconds for the image, -1 = unknown
    line: int | None = None  # line of the CSV file it was read from, if any


def _fmt(x: float) -> str:
    # repr() is the shortest string that parses back to the same float.
    return repr(float(x))


def _metres_to_mm_text(x: float) -> str:
    # Shift the decimal point of the exact repr instead of multiplying by 1000,
    # so that reading the text back gives the very same float in metres.
    return format(Decimal(repr(float(x))).scaleb(3), "f")


def metres_to_mm(x: float) -> float:
    """Millimetres exactly as written to (and read from) a results CSV for ``x`` metres."""
    return float(Decimal(repr(float(x))).scaleb(3))


def _mm_text_to_metres(text: str) -> float:
    return float(Decimal(text).scaleb(-3))


def write_results(path: str | os.PathLike, estimates: Iterable[PoseEstimate]) -> None:
    """Write estimates as a BOP results CSV (overwrites ``path``)."""
    path = os.fspath(path)
    lines = [HEADER]
    for i, e in enumerate(estimates):
        pose = np.asarray(e.pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise ValueError(f"estimate {i} (scene {e.scene_id}, image {e.im_id}, object {e.obj_id}): pose must be a finite 4x4 matrix")
        if not np.isfinite(e.score) or not np.isfinite(e.time):
            raise ValueError(f"estimate {i}: score and time must be finite")
        R = " ".join(_fmt(x) for x in pose[:3, :3].reshape(-1))
        t = " ".join(_metres_to_mm_text(x) for x in pose[:3, 3])
        lines.append(f"{int(e.scene_id)},{int(e.im_id)},{int(e.obj_id)},{_fmt(e.score)},{R},{t},{_fmt(e.time)}")
    parent = os.path.dirname(path)
    if parent:
        os.makedirs(parent, exist_ok=True)
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def read_results(path: str | os.PathLike) -> list[PoseEstimate]:
    """Read a BOP results CSV; errors name the file and line."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"results file not found: {path}")
    out = []
    with open(path) as f:
        for line_no, line in enumerate(f, 1):
            line = line.strip()
            if not line or (line_no == 1 and line.replace(" ", "") == HEADER):
                continue
            fields = line.split(",")
            if len(fields) != 7:
                raise ValueError(f"{path}:{line_no}: expected 7 comma-separated fields ({HEADER}), got {len(fields)}")
            try:
                scene_id, im_id, obj_id = (int(x) for x in fields[:3])
                score = float(fields[3])
                R = np.array([float(x) for x in fields[4].split()], dtype=np.float64)
                t = np.array([_mm_text_to_metres(x) for x in fields[5].split()], dtype=np.float64)
                time = float(fields[6])
            except (ValueError, InvalidOperation) as err:
                raise ValueError(f"{path}:{line_no}: not a number in {line!r} ({err!r})") from None
            if R.size != 9 or t.size != 3:
                raise ValueError(f"{path}:{line_no}: R needs 9 numbers and t 3, got {R.size} and {t.size}")
            pose = np.eye(4)
            pose[:3, :3] = R.reshape(3, 3)
            pose[:3, 3] = t
            out.append(PoseEstimate(scene_id, im_id, obj_id, pose, score, time, line=line_no))
    return out
