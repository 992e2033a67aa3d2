"""``/sessions``: create, inspect, reset, delete; the trajectory in JSON, KITTI or TUM."""

from __future__ import annotations

import json
from collections.abc import Iterator
from enum import StrEnum

import numpy as np
from anyio import to_thread
from fastapi import APIRouter, Response, status
from fastapi.responses import StreamingResponse

from dfvo_core.local_map import refined_trajectory
from service.api.deps import ManagerDep, OwnerDep
from service.api.errors import TrajectoryHasGaps
from service.api.schemas import SessionCreate, SessionPublic, error_responses, pose_public
from service.api.store import PoseRecord
from service.io.trajectory import TrajectoryFormat, format_pose_line, frame_gaps

router = APIRouter(prefix="/sessions", tags=["sessions"])


@router.get("", operation_id="list_sessions", responses=error_responses(401, 503))
async def list_sessions(manager: ManagerDep, owner: OwnerDep) -> list[SessionPublic]:
    """The caller's sessions (every session when the service has no API keys)."""
    return await to_thread.run_sync(manager.list_sessions, owner)


@router.post("", status_code=status.HTTP_201_CREATED, operation_id="create_session",
             responses=error_responses(400, 401, 422, 429, 503))  # fmt: skip
async def create_session(
    body: SessionCreate, manager: ManagerDep, owner: OwnerDep, response: Response
) -> SessionPublic:
    session_id = await to_thread.run_sync(manager.create, body, owner)
    response.headers["Location"] = f"/sessions/{session_id}"
    return await to_thread.run_sync(manager.describe, session_id, owner)


@router.get("/{session_id}", operation_id="get_session", responses=error_responses(401, 404, 503))
async def get_session(session_id: str, manager: ManagerDep, owner: OwnerDep) -> SessionPublic:
    return await to_thread.run_sync(manager.describe, session_id, owner)


@router.post("/{session_id}/reset", operation_id="reset_session", responses=error_responses(401, 404, 503))
async def reset_session(session_id: str, manager: ManagerDep, owner: OwnerDep) -> SessionPublic:
    await to_thread.run_sync(manager.reset, session_id, owner)
    return await to_thread.run_sync(manager.describe, session_id, owner)


@router.delete("/{session_id}", status_code=status.HTTP_204_NO_CONTENT, operation_id="delete_session",
               responses=error_responses(401, 404, 503))  # fmt: skip
async def delete_session(session_id: str, manager: ManagerDep, owner: OwnerDep) -> Response:
    await to_thread.run_sync(manager.delete, session_id, owner)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


class TrajectoryQueryFormat(StrEnum):
    JSON = "json"
    KITTI = "kitti"  # line N is frame N: refused (409 trajectory_has_gaps) when frames are missing
    KITTI_INDEXED = "kitti-indexed"  # the frame index, then the 12 numbers (what dfvo eval pairs by index)
    TUM = "tum"  # the frame's timestamp, or its index when it was sent without one


class TrajectoryKind(StrEnum):
    ONLINE = "online"  # each frame's pose as it was answered
    REFINED = "refined"  # with the local map: every pose after the later windowed adjustments (else = online)


def _pose(rec: PoseRecord) -> np.ndarray:
    T = np.eye(4)
    T[:3, :4] = np.array(rec.pose_3x4).reshape(3, 4)
    return T


def _refined(records: list[PoseRecord]) -> dict[int, np.ndarray]:
    """The poses after every revision the records carry (``dfvo_core.local_map.refined_trajectory``)."""
    frames = [(rec.frame_index, _pose(rec), bool(rec.result.get("keyframe")),
               tuple((v["frame_index"], np.array(v["T_w_c"])) for v in rec.result.get("revisions") or ()))
              for rec in records]  # fmt: skip
    return refined_trajectory(frames)


def _lines(records: list[PoseRecord], fmt: TrajectoryQueryFormat, kind: TrajectoryKind) -> Iterator[str]:
    poses = _refined(records) if kind is TrajectoryKind.REFINED else None
    if fmt is TrajectoryQueryFormat.JSON:
        yield "["
        for n, rec in enumerate(records):
            body = rec.result
            if poses is not None:
                body = {**body, "pose": pose_public(poses[rec.frame_index]).model_dump()}
            yield ("," if n else "") + json.dumps(body)
        yield "]\n"
        return
    for rec in records:
        T = _pose(rec) if poses is None else poses[rec.frame_index]
        stamp = rec.timestamp if rec.timestamp is not None else float(rec.frame_index)
        yield format_pose_line(T, TrajectoryFormat(str(fmt)), stamp, rec.frame_index) + "\n"


def _records(manager: ManagerDep, session_id: str, owner: str | None, fmt: TrajectoryQueryFormat) -> list[PoseRecord]:
    """The session's records; a plain KITTI file, whose line N is frame N, is refused when frames are missing
    (else a file evaluated against ground truth would pair poses with the wrong frames, silently)."""
    records = manager.trajectory(session_id, owner)
    gaps = frame_gaps(r.frame_index for r in records) if fmt is TrajectoryQueryFormat.KITTI else []
    if gaps:
        shown = ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in gaps[:5]) + (", …" if len(gaps) > 5 else "")
        raise TrajectoryHasGaps(
            f"frames {shown} were never sent, and a KITTI file's line N is frame N: ask format=kitti-indexed "
            "(the frame index, then the 12 numbers; dfvo eval pairs it by index) or format=tum"
        )
    return records


@router.get(
    "/{session_id}/trajectory",
    operation_id="get_trajectory",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/plain": {}, "application/json": {}}},
               **error_responses(401, 404, 409, 422, 503)},
)
async def get_trajectory(
    session_id: str, manager: ManagerDep, owner: OwnerDep, format: TrajectoryQueryFormat = TrajectoryQueryFormat.JSON,
    kind: TrajectoryKind = TrajectoryKind.ONLINE,
) -> StreamingResponse:
    """The trajectory so far: ``kind=online`` as answered frame by frame, ``kind=refined`` with the local
    map's later adjustments applied (the same as online for a session without the map)."""
    records = await to_thread.run_sync(_records, manager, session_id, owner, format)
    media = "application/json" if format is TrajectoryQueryFormat.JSON else "text/plain"
    return StreamingResponse(_lines(records, format, kind), media_type=media)
