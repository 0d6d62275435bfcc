"""Pose estimates in the BOP results CSV format.

One line per estimate: ``scene_id,im_id,obj_id,score,R,t,time`` where R is the
row-major rotation (9 numbers) and t the translation in mm (3 numbers), both
space-separated inside their field, and time the seconds spent on the whole
image (-1 when unknown). Inside cir poses are 4x4 matrices in metres.
"""
from __future__ import annotations

import os
from decimal import Decimal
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


def format_rows(estimates: Iterable[PoseEstimate]) -> list[str]:
    """The CSV lines (no header) of ``estimates``; ``ValueError`` naming the first bad one."""
    lines = []
    for i, e in enumerate(estimates):
        pose = np.asarray(e.pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise ValueError(f"estimate {i} (scene {e.scene_id}, image {e.im_id}, object {e.obj_id}): pose must be a finite 4x4 matrix")
        if not np.isfinite(e.score) or not np.isfinite(e.time):
            raise ValueError(f"estimate {i}: score and time must be finite")
        R = " ".join(_fmt(x) for x in pose[:3, :3].reshape(-1))
        t = " ".join(_metres_to_mm_text(x) for x in pose[:3, 3])
        lines.append(f"{int(e.scene_id)},{int(e.im_id)},{int(e.obj_id)},{_fmt(e.score)},{R},{t},{_fmt(e.time)}")
    return lines


def write_results(path: str | os.PathLike, estimates: Iterable[PoseEstimate]) -> None:
    """Write estimates as a BOP results CSV, atomically: ``path`` is replaced only once the file is complete."""
    from ..io import atomic_write

    lines = [HEADER] + format_rows(estimates)
    with atomic_write(os.fspath(path)) as f:
        f.write("\n".join(lines) + "\n")


class PartialResults:
    """A results CSV appended to as images finish (``PATH.partial``), moved to ``PATH`` by :meth:`finish`.

    Each :meth:`append` writes whole lines and flushes them, so after a crash or Ctrl-C the partial file
    holds every finished image; ``resume=True`` keeps such a file and :attr:`done` names its images.
    """

    def __init__(self, path: str | os.PathLike, *, resume: bool = False):
        self.path = os.fspath(path)
        self.partial = self.path + ".partial"
        self.kept: list[PoseEstimate] = []
        if resume and os.path.exists(self.partial):
            _drop_unfinished_line(self.partial)
            self.kept = read_results(self.partial, allow_empty=True)
        else:
            folder = os.path.dirname(os.path.abspath(self.partial))
            os.makedirs(folder, exist_ok=True)
            with open(self.partial, "w") as f:
                f.write(HEADER + "\n")
        self._file = open(self.partial, "a")

    @property
    def done(self) -> set[tuple[int, int]]:
        """(scene_id, im_id) of the images already in the file."""
        return {(e.scene_id, e.im_id) for e in self.kept}

    def append(self, estimates: list[PoseEstimate]) -> None:
        text = "".join(line + "\n" for line in format_rows(estimates))  # all checked before anything is written
        self._file.write(text)
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def finish(self) -> None:
        """Close and move the partial file to its final name (atomic: a rename in one folder)."""
        self.close()
        os.replace(self.partial, self.path)


def _drop_unfinished_line(path: str) -> None:
    # a run killed in the middle of a write leaves a last line without its newline: drop it
    with open(path, "rb+") as f:
        data = f.read()
        if data and not data.endswith(b"\n"):
            f.truncate(data.rfind(b"\n") + 1)


def read_results(path: str | os.PathLike, *, allow_empty: bool = False) -> list[PoseEstimate]:
    """Read a BOP results CSV; errors (``ValueError``, ``FileNotFoundError``) name the file and line.

    A UTF-8 byte order mark before the header is accepted. A file without any row is an error
    unless ``allow_empty``.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"results file not found: {path}")
    with open(path, "rb") as f:
        data = f.read()
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        line_no = 1 + data[:err.start].count(b"\n")
        raise ValueError(f"{path}:{line_no}: not UTF-8 text ({err.reason} at byte {err.start})") from None
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")  # the universal newlines of open()
    out = []
    for line_no, line in enumerate(lines, 1):
        line = line.strip()
        if not line or (line_no == 1 and line.replace(" ", "") == HEADER):
            continue
        out.append(_parse_line(path, line_no, line))
    if not out and not allow_empty:
        raise ValueError(f"{path}: no rows (the file is empty or holds only the header {HEADER})")
    return out


def _parse_line(path: str, line_no: int, line: str) -> PoseEstimate:
    fields = line.split(",")
    if len(fields) != 7:
        raise ValueError(f"{path}:{line_no}: expected 7 comma-separated fields ({HEADER}), got {len(fields)}")
    try:
        scene_id, im_id, obj_id = (int(x) for x in fields[:3])
        score = float(fields[3])
        R = np.array([float(x) for x in fields[4].split()], dtype=np.float64)
        t = np.array([_mm_text_to_metres(x) for x in fields[5].split()], dtype=np.float64)
        time = float(fields[6])
    except (ValueError, ArithmeticError) as err:  # decimal's InvalidOperation and Overflow are ArithmeticErrors
        raise ValueError(f"{path}:{line_no}: not a number in {line[:200]!r} ({err!r})") from None
    if R.size != 9 or t.size != 3:
        raise ValueError(f"{path}:{line_no}: R needs 9 numbers and t 3, got {R.size} and {t.size}")
    pose = np.eye(4)
    pose[:3, :3] = R.reshape(3, 3)
    pose[:3, 3] = t
    return PoseEstimate(scene_id, im_id, obj_id, pose, score, time, line=line_no)
