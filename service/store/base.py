"""The session store interface (one small protocol, two implementations)."""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator
from contextlib import AbstractContextManager
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

__all__ = ["PoseRecord", "SessionStore", "StoreUnavailableError"]


class StoreUnavailableError(RuntimeError):
    """The store cannot be reached; nothing was acknowledged."""


@dataclass(frozen=True)
class PoseRecord:
    """One trajectory entry as stored: everything a client got back for that frame."""

    frame_index: int
    timestamp: float | None
    pose_3x4: list[float]  # row-major T_w_c
    result: dict[str, Any]  # the full per-frame response body

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str | bytes) -> PoseRecord:
        data = json.loads(text)
        return cls(int(data["frame_index"]), data["timestamp"], list(data["pose_3x4"]), dict(data["result"]))

    def to_compact(self) -> bytes:
        """~0.4 KB: both poses as 24 float64, the rest as compact JSON (timings are not kept)."""
        rel = self.result["relative_pose"]["T_w_c"]
        poses = struct.pack("<24d", *self.pose_3x4, *(v for row in rel[:3] for v in row))
        rest = {k: v for k, v in self.result.items() if k not in ("pose", "relative_pose", "timings_ms", "session_id")}
        return poses + json.dumps(rest, separators=(",", ":")).encode()

    @classmethod
    def from_compact(cls, session_id: str, data: bytes) -> PoseRecord:
        from service.schemas import pose_public

        values = struct.unpack_from("<24d", data)
        rest = json.loads(data[struct.calcsize("<24d") :])
        T, T_rel = np.eye(4), np.eye(4)
        T[:3, :4] = np.array(values[:12]).reshape(3, 4)
        T_rel[:3, :4] = np.array(values[12:]).reshape(3, 4)
        result = {**rest, "session_id": session_id, "pose": pose_public(T).model_dump(),
                  "relative_pose": pose_public(T_rel).model_dump(), "timings_ms": {}}  # fmt: skip
        return cls(int(rest["frame_index"]), rest["timestamp"], list(values[:12]), result)


class SessionStore(Protocol):
    """Session metadata, the tracker-state checkpoint and the trajectory, per session id.

    ``commit`` stores a frame's pose and the state after it in one step: a client is answered only
    after both are durable, so nothing acknowledged is lost.
    """

    backend: str

    def create(self, session_id: str, meta: dict[str, Any], ttl_s: int) -> None: ...
    def meta(self, session_id: str) -> dict[str, Any] | None: ...
    def count(self) -> int: ...
    def state(self, session_id: str) -> bytes | None: ...
    def commit(self, session_id: str, record: PoseRecord, state: bytes, ttl_s: int) -> None: ...
    def last(self, session_id: str) -> PoseRecord | None: ...
    def find(self, session_id: str, frame_index: int) -> PoseRecord | None: ...
    def trajectory(self, session_id: str) -> Iterator[PoseRecord]: ...
    def reset(self, session_id: str) -> None: ...
    def delete(self, session_id: str) -> bool: ...
    def lock(self, session_id: str, timeout_s: float) -> AbstractContextManager[None]: ...
    def ping(self) -> bool: ...
