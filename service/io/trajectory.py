"""Trajectory files that evo and the KITTI devkit read as they are.

* KITTI: one line per frame, 12 numbers, row-major 3x4 ``T_w_c``; line N is frame N, so a trajectory
  with missing frames cannot be written in it (:func:`frame_gaps` finds them).
* KITTI indexed: the frame index, then the 12 numbers (the reference implementation's output; ``dfvo eval``
  pairs it by index, evo does not read it).
* TUM: ``timestamp tx ty tz qx qy qz qw`` (Hamilton quaternion, w last), ``#`` comments allowed.

Reading infers the format from the column count (12 or 13: KITTI, 8: TUM). Errors name the file and line.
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
    "EvalPairs",
    "PoseEntry",
    "TrajectoryFormat",
    "format_pose_line",
    "frame_gaps",
    "pairs_for_eval",
    "read_trajectory",
    "write_trajectory",
]

F64 = NDArray[np.float64]


class TrajectoryFormat(StrEnum):
    KITTI = "kitti"
    KITTI_INDEXED = "kitti-indexed"
    TUM = "tum"


@dataclass(frozen=True)
class PoseEntry:
    """One pose: key is the frame index (KITTI) and ``timestamp`` the time in seconds (TUM)."""

    key: float
    T_w_c: F64
    timestamp: float | None = None


def format_pose_line(
    T_w_c: F64, fmt: TrajectoryFormat, timestamp: float | None = None, frame_index: int | None = None
) -> str:
    """One trajectory line (no newline); KITTI indexed needs ``frame_index``, TUM ``timestamp``."""
    if fmt is TrajectoryFormat.KITTI:
        return " ".join(f"{v:.9e}" for v in T_w_c[:3, :4].ravel())
    if fmt is TrajectoryFormat.KITTI_INDEXED:
        if frame_index is None:
            raise InvalidInputError("indexed KITTI lines need a frame index")
        return f"{frame_index} " + " ".join(f"{v:.9e}" for v in T_w_c[:3, :4].ravel())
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
        path_or_stream.write(format_pose_line(e.T_w_c, fmt, e.timestamp, int(e.key)) + "\n")


def frame_gaps(frame_indices: Iterable[int]) -> list[tuple[int, int]]:
    """The frame ranges ``(first, last)`` missing from increasing indices counted from frame 0: what a
    plain KITTI file (line N is frame N) cannot hold."""
    gaps, expected = [], 0
    for k in frame_indices:
        if k > expected:
            gaps.append((expected, k - 1))
        expected = k + 1
    return gaps


def _orthonormal(R: F64) -> F64:
    U, _, Vt = np.linalg.svd(R)
    out: F64 = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return out


def _is_path(path_or_text: str | Path | TextIO) -> bool:
    return isinstance(path_or_text, Path) or (isinstance(path_or_text, str) and "\n" not in path_or_text)


def _lines(path_or_text: str | Path | TextIO) -> Iterator[tuple[int, str]]:
    if isinstance(path_or_text, Path) or (isinstance(path_or_text, str) and "\n" not in path_or_text):
        path = Path(path_or_text)
        if not path.exists():
            raise InvalidInputError(f"trajectory {path} does not exist")
        try:
            text = path.read_text()
        except UnicodeDecodeError as exc:
            raise InvalidInputError(
                f"{path} is not a trajectory file (byte {exc.start} is not text): pass a KITTI or TUM pose file"
            ) from exc
        except OSError as exc:
            raise InvalidInputError(f"cannot read trajectory {path}: {exc.strerror or exc}") from exc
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
    """Read a KITTI (12 or 13 columns) or TUM (8 columns) trajectory; ``fmt=None`` infers it. Errors
    about a line name the file it is in."""
    where = f"{path_or_text}, " if _is_path(path_or_text) else ""
    entries: list[PoseEntry] = []
    for number, line in _lines(path_or_text):
        try:
            values = [float(v) for v in line.replace(",", " ").split()]
        except ValueError as exc:
            raise InvalidInputError(f"{where}line {number}: not a list of numbers") from exc
        n = len(values)
        kind = fmt or (TrajectoryFormat.TUM if n == 8 else TrajectoryFormat.KITTI)
        if kind in (TrajectoryFormat.KITTI, TrajectoryFormat.KITTI_INDEXED) and n in (12, 13):
            T = np.eye(4)
            T[:3, :4] = np.array(values[n - 12 :]).reshape(3, 4)
            key = values[0] if n == 13 else float(len(entries))
            entries.append(PoseEntry(key, T))
        elif kind is TrajectoryFormat.TUM and n == 8:
            T = np.eye(4)
            q = np.array(values[4:8])
            if not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
                raise InvalidInputError(f"{where}line {number}: invalid quaternion")
            T[:3, :3] = Rotation.from_quat(q).as_matrix()
            T[:3, 3] = values[1:4]
            entries.append(PoseEntry(float(len(entries)), T, values[0]))
        else:
            raise InvalidInputError(
                f"{where}line {number}: {n} values is not a {kind} pose (KITTI: 12 or 13, TUM: 8)"
            )
        if not np.isfinite(entries[-1].T_w_c).all():
            raise InvalidInputError(f"{where}line {number}: non-finite pose")
    if not entries:
        raise InvalidInputError(f"{where}the trajectory holds no poses")
    return entries


@dataclass(frozen=True)
class EvalPairs:
    """Ground truth and estimate keyed alike, and how they were paired (said beside the metrics)."""

    gt: dict[float, F64]
    pred: dict[float, F64]
    how: str
    warning: str | None = None


def pairs_for_eval(gt_entries: list[PoseEntry], pred_entries: list[PoseEntry], pred_name: str) -> EvalPairs:
    """Pair by timestamp when both files carry them (TUM), else by frame index (KITTI: the line number, or
    the leading index of the 13-column form). A TUM estimate against a KITTI ground truth pairs by its
    timestamps only when they are frame numbers (what the service writes for frames sent without one)."""
    from service.io.datasets.tum import associate

    pred_stamps = [e.timestamp for e in pred_entries]
    gt_stamps = [e.timestamp for e in gt_entries]
    if all(t is not None for t in pred_stamps) and all(t is not None for t in gt_stamps):
        idx = associate([float(t or 0) for t in pred_stamps], [float(t or 0) for t in gt_stamps])
        matched = [(i, j) for i, j in enumerate(idx) if j is not None]
        if len(matched) < 2:
            raise InvalidInputError(
                f"{len(matched)} of the {len(pred_entries)} timestamps in {pred_name} are within 20 ms of a "
                f"ground-truth timestamp (estimate {pred_stamps[0]:.3f}…{pred_stamps[-1]:.3f} s, ground truth "
                f"{gt_stamps[0]:.3f}…{gt_stamps[-1]:.3f} s)"
            )
        gt = {float(n): gt_entries[j].T_w_c for n, (_, j) in enumerate(matched)}
        pred = {float(n): pred_entries[i].T_w_c for n, (i, _) in enumerate(matched)}
        unpaired = len(pred_entries) - len(matched)
        note = f"{unpaired} poses of {pred_name} have no ground truth within 20 ms and are left out"
        return EvalPairs(gt, pred, "by timestamp (within 20 ms)", note if unpaired else None)
    if any(t is not None for t in (*pred_stamps, *gt_stamps)):
        stamped = pred_entries if pred_stamps[0] is not None else gt_entries
        if not all(float(e.timestamp or 0).is_integer() for e in stamped):
            raise InvalidInputError(
                "one trajectory is TUM (timestamps) and the other KITTI (frame numbers): give both in one format"
            )
        keyed = [PoseEntry(float(e.timestamp or 0), e.T_w_c) for e in stamped]
        if stamped is pred_entries:
            pred_entries = keyed
        else:
            gt_entries = keyed
    gt = {e.key: e.T_w_c for e in gt_entries}
    pred = {e.key: e.T_w_c for e in pred_entries}
    missing = [k for k in pred if k not in gt]
    if missing:
        raise InvalidInputError(
            f"{len(missing)} of {len(pred)} poses in {pred_name} have no ground-truth frame "
            f"(first: frame {int(missing[0])}; the ground truth has frames {int(min(gt))}–{int(max(gt))})"
        )
    warning = None
    if len(pred) < len(gt):
        keys = sorted(pred)
        contiguous = keys == list(np.arange(keys[0], keys[0] + len(keys)))
        span = f"frames {int(keys[0])}–{int(keys[-1])}" + ("" if contiguous else ", with gaps")
        warning = f"{pred_name} holds {len(pred)} poses, the ground truth {len(gt)}: the metrics cover {span} only"
        if contiguous and keys[0] == 0:  # maybe a 12-column file of a gapped run, which no pairing can undo
            warning += " (in a 12-column KITTI file line N is frame N: frames missing from it pair wrongly)"
    return EvalPairs(gt, pred, "by frame index", warning)
