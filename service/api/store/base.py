"""The session store interface (one small protocol, two implementations)."""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from dfvo_core.types import FrameResult, MetricVerdict, ScaleSource, TrackingMethod, TrackingState

__all__ = [
    "FrameTxn",
    "KeptChange",
    "LockLostError",
    "PendingCommit",
    "PoseRecord",
    "SessionMissingError",
    "SessionStore",
    "StoreUnavailableError",
]


class StoreUnavailableError(RuntimeError):
    """The store cannot be reached; nothing was acknowledged."""


class SessionMissingError(LookupError):
    """The session has no metadata (never created, deleted or expired)."""


class LockLostError(RuntimeError):
    """The session's lock expired and another holder may have it: the frame was not committed."""


@dataclass(frozen=True)
class KeptChange:
    """The write-once parts of a checkpoint that a commit changes: the local map's kept keyframe images,
    each an ``encode_arrays`` segment by its array's name (~0.3 MB at 640×480), written once when its
    keyframe is kept (``add``) and dropped when it is not any more (``drop``), in the same atomic step as
    the checkpoint they belong to. The store hands them back after the checkpoint
    (:meth:`SessionStore.state`), so a 12-keyframe archive (3.7 MB) does not cross with every frame."""

    add: dict[str, bytes] = field(default_factory=dict)
    drop: tuple[str, ...] = ()


@dataclass(frozen=True)
class PoseRecord:
    """One trajectory entry as stored: everything a client got back for that frame.

    A record read back from its compact form builds its response body only when ``result`` is asked
    for (the per-frame path reads just the index and the pose of the newest record)."""

    frame_index: int
    timestamp: float | None
    pose_3x4: list[float]  # row-major T_w_c
    body: dict[str, Any] | None  # the full per-frame response body (None: built from ``compact`` on demand)
    relative_3x4: list[float] | None = None  # row-major T_ref_cur at full precision (else from the result)
    compact: tuple[str, bytes] | None = field(default=None, repr=False, compare=False)  # (session id, bytes)

    @property
    def result(self) -> dict[str, Any]:
        if self.body is None:
            assert self.compact is not None, "a record has a body or its compact form"
            object.__setattr__(self, "body", _result_of_compact(*self.compact))
        assert self.body is not None
        return self.body

    @classmethod
    def of_result(cls, session_id: str, r: FrameResult) -> PoseRecord:
        """The record of a tracked frame, straight from the tracker's result (its response body is
        built from the compact form when asked for, as for a record read back from a store)."""
        pose, rel = r.T_w_cur[:3].ravel().tolist(), r.T_ref_cur[:3].ravel().tolist()
        fields = {"scale": r.scale, "method": str(r.method), "tracking_state": str(r.state),
                  "scale_source": str(r.scale_source), "metric": r.metric,
                  "metric_verdict": None if r.metric_verdict is None else str(r.metric_verdict),
                  "diagnostics": r.diagnostics(),
                  "timings_ms": {"pipeline": float(sum(r.timings_ms.values()))},
                  "keyframe": r.keyframe,
                  "revisions": [{"frame_index": f, "T_w_c": T.tolist()} for f, T in r.revisions]}  # fmt: skip
        data = cls(r.frame_index, r.timestamp, pose, fields, rel).to_compact()
        return cls(r.frame_index, r.timestamp, pose, None, rel, (session_id, data))

    def to_compact(self) -> bytes:
        """~0.32 KB: a fixed binary layout (poses as float64, counts as int32, enums as bytes), the local
        map's keyframe flag and revisions (frame index and 3x4 pose each, 104 B a revision, keyframes
        only: ~0.5 KB with a 6-keyframe window), then the fallback reason's text; of the timings only the
        pipeline's total is kept (the viewer's latency)."""
        if self.compact is not None:
            return self.compact[1]
        r = self.result
        d = r["diagnostics"]
        rel = self.relative_3x4 or [v for row in r["relative_pose"]["T_ref_cur"][:3] for v in row]
        nan = float("nan")
        head = _COMPACT.pack(
            _COMPACT_VERSION, self.frame_index, nan if self.timestamp is None else self.timestamp,
            *self.pose_3x4, *rel,
            nan if r["scale"] is None else float(r["scale"]),
            *(nan if d.get(k) is None else float(d[k]) for k in _FLOATS_NOW),
            float((r.get("timings_ms") or {}).get("pipeline", nan)),
            *(int(d.get(k) or 0) for k in _COUNTS),
            _METHODS.index(r["method"]), _STATES.index(r["tracking_state"]), _SOURCES.index(r["scale_source"]),
            int(bool(r["metric"])) | (_VERDICTS.index(r.get("metric_verdict")) << 1),
            int(bool(r.get("keyframe"))), len(r.get("revisions") or ()),
            -1 if d.get("revisited_keyframe") is None else int(d["revisited_keyframe"]),
        )  # fmt: skip
        revisions = b"".join(_REVISION.pack(v["frame_index"], *(x for row in v["T_w_c"][:3] for x in row))
                             for v in r.get("revisions") or ())  # fmt: skip
        return head + revisions + (d["reason"] or "").encode()

    @classmethod
    def from_compact(cls, session_id: str, data: bytes) -> PoseRecord:
        values = _layout(data).unpack_from(data)
        frame_index, stamp = values[1:3]
        poses = values[3:27]
        return cls(int(frame_index), _opt(stamp), list(poses[:12]), None, list(poses[12:]), (session_id, data))


def _opt(v: float) -> float | None:
    return None if math.isnan(v) else float(v)


def _result_of_compact(session_id: str, data: bytes) -> dict[str, Any]:
    from service.api.schemas import frame_poses_public

    layout = _layout(data)
    values = layout.unpack_from(data)
    frame_index, stamp = values[1:3]
    poses = values[3:27]
    names = _FLOAT_NAMES[data[0]]
    floats = dict(zip(names, values[28 : 28 + len(names)], strict=True))
    pipeline_ms = floats.pop("pipeline_ms", float("nan"))
    scale = values[27]
    tail = 1 if data[0] >= 7 else 0  # the revisited keyframe (-1: none) ends the layout from version 7
    enums = values[-6 - tail : -2 - tail] if data[0] >= 6 else values[-4:]
    counts = dict(zip(_COUNTS, values[28 + len(names) : 28 + len(names) + len(_COUNTS)], strict=True))
    method, state, source, metric = enums
    keyframe, n_revisions = (bool(values[-2 - tail]), int(values[-1 - tail])) if data[0] >= 6 else (False, 0)
    revisited = int(values[-1]) if tail and values[-1] >= 0 else None
    revisions = []
    for k in range(n_revisions):
        f, *row_major = _REVISION.unpack_from(data, layout.size + k * _REVISION.size)
        T_kf = np.eye(4)
        T_kf[:3, :4] = np.array(row_major).reshape(3, 4)
        revisions.append({"frame_index": int(f), "T_w_c": T_kf.tolist()})
    reason = data[layout.size + n_revisions * _REVISION.size :].decode() or None
    T, T_rel = np.eye(4), np.eye(4)
    T[:3, :4] = np.array(poses[:12]).reshape(3, 4)
    T_rel[:3, :4] = np.array(poses[12:]).reshape(3, 4)
    pose, relative = (p.model_dump() for p in frame_poses_public(T, T_rel))
    return {
        "session_id": session_id, "frame_index": int(frame_index), "timestamp": _opt(stamp),
        "pose": pose, "relative_pose": relative,
        "tracking_state": _STATES[state], "method": _METHODS[method], "scale": _opt(scale),
        "scale_source": _SOURCES[source], "metric": bool(metric & 1), "metric_verdict": _VERDICTS[metric >> 1],
        "diagnostics": {**{k: int(counts.get(k, 0)) for k in _COUNTS},
                        **{k: _opt(floats.get(k, float("nan"))) for k in _FLOATS_NOW},
                        "revisited_keyframe": revisited, "reason": reason},
        "timings_ms": {} if math.isnan(pipeline_ms) else {"pipeline": pipeline_ms},
        "keyframe": keyframe, "revisions": revisions,
    }  # fmt: skip


_COMPACT_VERSION = 8
# version, frame index, timestamp, 24 pose values, scale, the float diagnostics (and the pipeline's ms),
# 5 counts, 4 enum bytes (the last: bit 0 metric, bits 1–2 the session's metric verdict); from version 6
# a keyframe byte and the number of revisions that follow the layout (each a frame index and 12 float64); from
# version 7 the older keyframe the local map returned to (int32, -1: none); from version 8 the scale filter's
# two inputs among the floats
_FLOATS = ("median_flow_px", "gric_e", "gric_h", "t_sigma_deg", "parallax_px", "evidence_cost")
_FLOATS_V5 = (*_FLOATS, "scale_confidence", "ground_height_m")
_FLOATS_NOW = (*_FLOATS_V5, "scale_network", "scale_relative")
_COUNTS = ("correspondences", "essential_inliers", "cheirality", "pnp_inliers", "scale_inliers")
_FLOAT_NAMES = {
    2: _FLOATS[:3],  # records written before the direction evidence
    3: _FLOATS,  # before the pipeline's time
    4: (*_FLOATS, "pipeline_ms"),  # before the evidence for the metres
    5: (*_FLOATS_V5, "pipeline_ms"),  # before the local map
    6: (*_FLOATS_V5, "pipeline_ms"),  # before the map returned to older keyframes
    7: (*_FLOATS_V5, "pipeline_ms"),  # before the scale filter's inputs
    _COMPACT_VERSION: (*_FLOATS_NOW, "pipeline_ms"),
}
_LAYOUTS = {v: struct.Struct(f"<Bqd24d{1 + len(names)}d{len(_COUNTS)}i4B" + ("BH" if v >= 6 else "")
                             + ("i" if v >= 7 else ""))
            for v, names in _FLOAT_NAMES.items()}  # fmt: skip
_REVISION = struct.Struct("<q12d")
_COMPACT = _LAYOUTS[_COMPACT_VERSION]


def _layout(data: bytes) -> struct.Struct:
    """The binary layout of a stored record, by its version byte (older records stay readable)."""
    layout = _LAYOUTS.get(data[0]) if data else None
    if layout is None:
        raise ValueError(f"unknown trajectory record version {data[0] if data else None}")
    return layout


_METHODS = [str(m) for m in TrackingMethod]
_STATES = [str(s) for s in TrackingState]
_SOURCES = [str(s) for s in ScaleSource]
_VERDICTS: list[str | None] = [None, *(str(v) for v in MetricVerdict)]  # None: not judged (older records)


class FrameTxn(Protocol):
    """One frame of one session, under the session's lock (see :meth:`SessionStore.frame`).

    ``meta`` is the session's metadata and ``last`` its newest trajectory record when the lock was
    taken (read in the same round trip);
    ``commit`` stores the frame's pose and the state after it and releases the lock, in one step and
    only while the lock is still this holder's (else :class:`LockLostError`, nothing written): a
    client is answered only after both are durable, so nothing acknowledged is lost.

    ``stage`` writes the bulk of the coming checkpoint (its arrays, known before tracking) under this
    holder's own key, invisible to readers, while the frame is still being tracked; a commit with
    ``staged=True`` then appends ``state`` to it, and only that small rest crosses on the answer's
    path. Leaving without a commit drops what was staged.
    """

    meta: dict[str, Any]
    last: PoseRecord | None
    watched: bool  # someone watches the session's viewer: keep this frame's view (SessionStore.set_view)
    generation: str  # the session's reset generation when the lock was taken

    def stage(self, bulk: bytes) -> None: ...
    def replicated(self) -> None:
        """Until everything the session holds is on as many replicas as the store acknowledges frames
        after (at once where it waits for none): a repeated frame is answered again only then.
        :class:`StoreUnavailableError` when they do not have it in time."""
        ...

    def commit(self, record: PoseRecord, state: bytes, ttl_s: int, staged: bool = False,
               kept: KeptChange | None = None) -> None: ...  # fmt: skip
    def send_commit(self, record: PoseRecord, rest: bytes, ttl_s: int, kept: KeptChange | None = None) -> PendingCommit:
        """The staged commit (``commit(record, rest, ttl_s, staged=True, kept=kept)``) sent now and finished by
        :meth:`PendingCommit.wait`: its round trip runs while the caller goes on in the same thread
        (building the answer), with no second thread to hand the work to. ``wait`` must be called."""
        ...


@dataclass(frozen=True)
class RecordPage:
    records: list[PoseRecord]  # oldest first
    cursor: str | None  # where the next page starts (opaque)
    restarted: bool = False  # the session was reset since the cursor: the records start from its first frame


class PendingCommit(Protocol):
    def wait(self) -> None:
        """Until the commit is durable; :class:`LockLostError` when it was refused (nothing written)."""
        ...


class SessionStore(Protocol):
    """Session metadata, the tracker-state checkpoint and the trajectory, per session id."""

    backend: str

    def create(self, session_id: str, meta: dict[str, Any], ttl_s: int) -> None: ...
    def meta(self, session_id: str) -> dict[str, Any] | None: ...
    def count(self) -> int: ...
    def ids(self) -> list[str]:
        """The ids of the sessions alive, in no particular order."""
        ...

    def state(self, session_id: str) -> bytes | None:
        """The newest checkpoint, followed by the kept segments committed with it (:class:`KeptChange`)."""
        ...

    def last(self, session_id: str) -> PoseRecord | None: ...
    def find(self, session_id: str, frame_index: int) -> PoseRecord | None: ...
    def trajectory(self, session_id: str) -> Iterator[PoseRecord]: ...
    def records_after(self, session_id: str, cursor: str | None, limit: int = 500) -> RecordPage:
        """At most ``limit`` records committed after ``cursor`` (None: from the first), oldest first, and the
        cursor after them (an opaque string; the same one when nothing is new). After a reset the records
        start again from the session's first frame, and the page says so (``restarted``)."""
        ...

    def set_ground_truth(self, session_id: str, data: bytes, ttl_s: int) -> None:
        """Keep a session's ground-truth poses (what its viewer draws beside the estimate); a reset keeps them."""
        ...

    def ground_truth(self, session_id: str) -> bytes | None: ...
    def mark_watched(self, session_id: str, ttl_s: int) -> None:
        """A viewer watches the session for ``ttl_s`` more seconds: the frames committed meanwhile say so
        (``FrameTxn.watched``) and keep their view. Nothing is kept of frames nobody watches."""
        ...

    def set_view(self, session_id: str, data: bytes, frame_index: int, generation: str, ttl_s: int) -> bool:
        """Keep a frame's view (its image and selected correspondences, an opaque blob) as the newest, unless
        the session is gone, was reset since ``generation`` or has a newer one (False then); a reset drops
        it."""
        ...

    def view(self, session_id: str) -> bytes | None: ...
    def reset(self, session_id: str) -> None: ...
    def delete(self, session_id: str) -> bool: ...
    def lock(self, session_id: str, timeout_s: float) -> AbstractContextManager[None]: ...
    def frame(self, session_id: str, timeout_s: float) -> AbstractContextManager[FrameTxn]:
        """The session's lock for one frame (``TimeoutError`` when another holder keeps it past
        ``timeout_s``, :class:`SessionMissingError` at once when the session has no metadata);
        leaving without a commit releases it."""
        ...

    def ping(self) -> bool: ...
    def close(self) -> None:
        """Release the connections (the app's lifespan calls it at shutdown)."""
        ...
