"""Trajectory files that evo and the KITTI devkit read as they are.

* KITTI: one line per frame, 12 numbers, row-major 3x4 ``T_w_c``. Reading also accepts the 13-number
  form with a leading frame index (the reference implementation's output).
* TUM: ``timestamp tx ty tz qx qy qz qw`` (Hamilton quaternion, w last), ``#`` comments allowed.
"""

from __future__ import annotations

import io
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import TextIO

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from dfvo_core.errors import InvalidInputError

__all__ = [
    "PoseEntry",
    "TrajectoryFormat",
    "format_pose_line",
    "read_trajectory",
    "write_trajectory",
]

F64 = NDArray[np.float64]


class TrajectoryFormat(StrEnum):
    KITTI = "kitti"
    TUM = "tum"


@dataclass(frozen=True)
class PoseEntry:
    """One pose: key is the frame index (KITTI) and ``timestamp`` the time in seconds (TUM)."""

    key: float
    T_w_c: F64
    timestamp: float | None = None


def format_pose_line(T_w_c: F64, fmt: TrajectoryFormat, timestamp: float | None = None) -> str:
    """One trajectory line (no newline)."""
    if fmt is TrajectoryFormat.KITTI:
        return " ".join(f"{v:.9e}" for v in T_w_c[:3, :4].ravel())
    if timestamp is None:
        raise InvalidInputError("TUM lines need a timestamp")
    q = Rotation.from_matrix(_orthonormal(T_w_c[:3, :3])).as_quat()  # x y z w
    t = T_w_c[:3, 3]
    return f"{timestamp:.6f} " + " ".join(f"{v:.9f}" for v in (*t, *q))


def write_trajectory(path_or_stream: str | Path | TextIO, entries: Iterable[PoseEntry], fmt: TrajectoryFormat) -> None:
    if isinstance(path_or_stream, str | Path):
        with open(path_or_stream, "w") as stream:
            write_trajectory(stream, entries, fmt)
        return
    for e in entries:
        path_or_stream.write(format_pose_line(e.T_w_c, fmt, e.timestamp) + "\n")


def _orthonormal(R: F64) -> F64:
    U, _, Vt = np.linalg.svd(R)
    out: F64 = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return out


def _lines(path_or_text: str | Path | TextIO) -> Iterator[tuple[int, str]]:
    if isinstance(path_or_text, Path) or (isinstance(path_or_text, str) and "\n" not in path_or_text):
        try:
            text = Path(path_or_text).read_text()
        except OSError as exc:
            raise InvalidInputError(f"cannot read trajectory {path_or_text}: {exc}") from exc
        stream: TextIO = io.StringIO(text)
    elif isinstance(path_or_text, str):
        stream = io.StringIO(path_or_text)
    else:
        stream = path_or_text
    for number, raw in enumerate(stream, start=1):
        line = raw.strip()
        if line and not line.startswith("#"):
            yield number, line


def read_trajectory(path_or_text: str | Path | TextIO, fmt: TrajectoryFormat | None = None) -> list[PoseEntry]:
    """Read a KITTI (12 or 13 columns) or TUM (8 columns) trajectory; ``fmt=None`` infers it."""
    entries: list[PoseEntry] = []
    for number, line in _lines(path_or_text):
        try:
            values = [float(v) for v in line.replace(",", " ").split()]
        except ValueError as exc:
            raise InvalidInputError(f"line {number}: not a list of numbers") from exc
        n = len(values)
        kind = fmt or (TrajectoryFormat.TUM if n == 8 else TrajectoryFormat.KITTI)
        if kind is TrajectoryFormat.KITTI and n in (12, 13):
            T = np.eye(4)
            T[:3, :4] = np.array(values[n - 12 :]).reshape(3, 4)
            key = values[0] if n == 13 else float(len(entries))
            entries.append(PoseEntry(key, T))
        elif kind is TrajectoryFormat.TUM and n == 8:
            T = np.eye(4)
            q = np.array(values[4:8])
            if not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
                raise InvalidInputError(f"line {number}: invalid quaternion")
            T[:3, :3] = Rotation.from_quat(q).as_matrix()
            T[:3, 3] = values[1:4]
            entries.append(PoseEntry(float(len(entries)), T, values[0]))
        else:
            raise InvalidInputError(f"line {number}: {n} values is not a {kind} pose (KITTI: 12 or 13, TUM: 8)")
        if not np.isfinite(entries[-1].T_w_c).all():
            raise InvalidInputError(f"line {number}: non-finite pose")
    if not entries:
        raise InvalidInputError("the trajectory holds no poses")
    return entries
