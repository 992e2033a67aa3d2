"""The live viewer: ``/view`` (the sessions), ``/sessions/{id}/view`` (one session's page) and
``/sessions/{id}/events``, the read-only event stream that feeds it.

The stream is server-sent events, read from the store, so a viewer on any replica sees the frames every
replica commits, and any number of viewers can watch one session while a client streams it. A viewer that
joins late first gets the trajectory so far. Events: ``session`` (what ``GET /sessions/{id}`` answers),
``ground_truth`` (when the session was given one), ``pose`` (one per frame, oldest first), ``frame`` (the
newest frame's image and selected correspondences: kept only while a viewer watches, so sent for the frames
committed since it joined, at most one per look), ``reset``,
``store_unavailable`` (it retries), ``gone`` (the session was deleted or expired: the stream ends). Every
asset the page needs is served from here (no CDN, no build step).
"""

from __future__ import annotations

import html
import json
import time
from collections.abc import AsyncIterator
from functools import cache
from importlib import resources
from typing import Any

import anyio
from anyio import to_thread
from fastapi import APIRouter, Query, Request
from fastapi.responses import HTMLResponse, Response, StreamingResponse
from pydantic import BaseModel

from service.api.deps import ManagerDep, OwnerDep, SettingsDep
from service.api.errors import InvalidParameters, NotFound, SessionNotFound, StoreUnavailable
from service.api.manager import SessionManager
from service.api.routes.frames import read_body
from service.api.schemas import error_responses
from service.api.store import PoseRecord
from service.api.view import view_event

router = APIRouter(tags=["viewer"])

_HEARTBEAT_S = 10.0
_VIEW_LOOKS = 10  # looks at the store for the newest pose's view after the last new pose
_MARK_S = 5.0  # how often a watcher renews its mark (service.api.view.WATCH_TTL_S: how long it lasts)
_ASSETS = {"viewer.js": "text/javascript", "viewer.css": "text/css"}


@cache
def _asset(name: str) -> str:
    return resources.files("service.api").joinpath("static", name).read_text(encoding="utf-8")


def _event(kind: str, data: Any) -> str:
    return f"event: {kind}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n"


def pose_event(record: PoseRecord) -> dict[str, Any]:
    """What the viewer draws of one frame: where the camera is, how it was tracked, what it cost."""
    r = record.result
    d = r["diagnostics"]
    return {
        "frame_index": r["frame_index"], "timestamp": r["timestamp"],
        "position": [row[3] for row in r["pose"]["T_w_c"][:3]], "T_w_c": r["pose"]["T_w_c"],
        "tracking_state": r["tracking_state"], "method": r["method"], "scale": r["scale"],
        "scale_source": r["scale_source"], "metric": r["metric"], "metric_verdict": r.get("metric_verdict"),
        "scale_confidence": d.get("scale_confidence"), "ground_height_m": d.get("ground_height_m"),
        "scale_network": d.get("scale_network"), "scale_relative": d.get("scale_relative"),
        "inliers": {k: d.get(k) for k in ("correspondences", "essential_inliers", "pnp_inliers", "scale_inliers")},
        "pipeline_ms": r["timings_ms"].get("pipeline"), "reason": d.get("reason"),
        "keyframe": bool(r.get("keyframe")), "revisions": r.get("revisions") or [],
    }  # fmt: skip


async def _events(
    request: Request, manager: SessionManager, session_id: str, owner: str | None, poll_s: float
) -> AsyncIterator[str]:
    described = await to_thread.run_sync(manager.describe, session_id, owner)
    yield _event("session", described.model_dump(mode="json"))
    truth = await to_thread.run_sync(manager.ground_truth, session_id, owner)
    if truth is not None:
        yield _event("ground_truth", truth)
    cursor: str | None = None
    last_index: int | None = None
    quiet_s = 0.0
    marked_at, view_index, view_looks = -_MARK_S, None, 0
    while not await request.is_disconnected():
        try:
            if time.monotonic() - marked_at >= _MARK_S:  # the frames from now on keep their view for us
                await to_thread.run_sync(manager.mark_watched, session_id, owner)
                marked_at = time.monotonic()
            look = await to_thread.run_sync(manager.watch, session_id, cursor, owner)
        except SessionNotFound:
            yield _event("gone", {"session_id": session_id})
            return
        except StoreUnavailable as exc:
            yield _event("store_unavailable", {"detail": exc.message, "retry_s": exc.retry_after_s})
            await anyio.sleep(float(exc.retry_after_s or 1))
            continue
        chunks = []
        if look.restarted and last_index is not None:
            chunks.append(_event("reset", {"session_id": session_id}))  # the store says so
            last_index = view_index = None
        elif not look.records and last_index is not None and look.newest_index is None:
            chunks.append(_event("reset", {"session_id": session_id}))  # reset, no frame since
            last_index = view_index = None
        for record in look.records:
            if last_index is not None and record.frame_index <= last_index:
                chunks.append(_event("reset", {"session_id": session_id}))  # reset, frames sent again since
                view_index = None
            chunks.append(_event("pose", pose_event(record)))
            last_index = record.frame_index
        # the view of a frame is stored just after its commit: looked for until it is the newest pose's,
        # for a few looks after the last new pose (a frame of before the viewer joined has none)
        view_looks = 0 if look.records or look.restarted else view_looks + 1
        if view_looks < _VIEW_LOOKS and last_index is not None and view_index != last_index:
            view_index = await _newest_view(manager, session_id, owner, view_index, chunks)
        cursor = look.cursor
        if chunks:
            quiet_s = 0.0
            yield "".join(chunks)
        elif quiet_s >= _HEARTBEAT_S:
            quiet_s = 0.0
            yield ": still here\n\n"  # a comment: keeps proxies from closing an idle stream
        if len(look.records) < 500:  # a full page: the next one at once (a late viewer's catch-up)
            await anyio.sleep(poll_s)
            quiet_s += poll_s


async def _newest_view(manager: SessionManager, session_id: str, owner: str | None, sent: int | None,
                       chunks: list[str]) -> int | None:  # fmt: skip
    """A ``frame`` event of the newest view when it is not the one sent last; the index of the one sent."""
    try:
        data = await to_thread.run_sync(manager.view, session_id, owner)
    except (StoreUnavailable, SessionNotFound):
        return sent  # the next look says what happened
    if data is None:
        return sent
    try:
        event = view_event(data)
    except ValueError:
        return sent
    if event["frame_index"] != sent:
        chunks.append(_event("frame", event))
    return int(event["frame_index"])


@router.get(
    "/sessions/{session_id}/events",
    operation_id="session_events",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}, "description": "server-sent events"},
               **error_responses(401, 404, 422, 503)},
)
async def session_events(
    session_id: str, request: Request, manager: ManagerDep, owner: OwnerDep,
    poll_s: float = Query(0.2, ge=0.05, le=5.0, description="how often the store is looked at"),
) -> StreamingResponse:  # fmt: skip
    """The session as events: ``session``, the trajectory so far as ``pose`` events, then each new pose as
    any replica commits it; ``frame``, the newest frame's working image (a JPEG data URL) and up to 300 of
    its selected correspondences (``[x_ref, y_ref, x_cur, y_cur]`` px), for frames committed while a viewer
    watches; ``reset``; ``gone`` ends the stream. Watching changes no pose: it only makes the frames keep
    their image while someone looks (for 15 s after the last watcher leaves)."""
    await to_thread.run_sync(manager.request_of, session_id, owner)  # unknown: 404 before the stream starts
    headers = {"Cache-Control": "no-store", "X-Accel-Buffering": "no"}  # nginx: pass events on at once
    return StreamingResponse(
        _events(request, manager, session_id, owner, poll_s), media_type="text/event-stream", headers=headers
    )


_PAGE: dict[int | str, dict[str, Any]] = {200: {"content": {"text/html": {}}, "description": "the page"}}


class GroundTruthStored(BaseModel):
    poses: int


@router.put(
    "/sessions/{session_id}/ground_truth",
    operation_id="put_ground_truth",
    responses=error_responses(401, 404, 413, 422, 503),
    openapi_extra={"requestBody": {"required": True, "content": {"text/plain": {"schema": {"type": "string"}}}}},
)
async def put_ground_truth(
    session_id: str, request: Request, manager: ManagerDep, owner: OwnerDep, settings: SettingsDep
) -> GroundTruthStored:
    """The session's ground truth, for its viewer to draw beside the estimate: a KITTI (12 numbers a line,
    line N is frame N; or the frame index first) or TUM (timestamp tx ty tz qx qy qz qw) trajectory as
    text. The viewer aligns it at the first frame. A reset keeps it; a new upload replaces it."""
    body = await read_body(request, settings.max_body_bytes)
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InvalidParameters("ground truth: the body is not UTF-8 text") from exc
    return GroundTruthStored(poses=await to_thread.run_sync(manager.set_ground_truth, session_id, text, owner))


@router.get("/sessions/{session_id}/view", operation_id="session_view",
            responses={**_PAGE, **error_responses(401, 404, 503)})  # fmt: skip
async def session_view(session_id: str, manager: ManagerDep, owner: OwnerDep) -> HTMLResponse:
    """The live viewer of one session: the top view of the trajectory as it grows, the newest frame's
    state, method and scale, and a timeline of state, method, scale, inliers and latency."""
    await to_thread.run_sync(manager.request_of, session_id, owner)
    page = _asset("viewer.html").replace("{{session_id}}", html.escape(session_id))
    return HTMLResponse(page, headers={"Cache-Control": "no-store"})


@router.get("/view", operation_id="viewer_index", responses=_PAGE)
async def viewer_index() -> HTMLResponse:
    """The sessions there are, each with a link to its viewer (the page lists them from ``GET /sessions``)."""
    return HTMLResponse(_asset("index.html"), headers={"Cache-Control": "no-store"})


@router.get("/static/{name}", operation_id="viewer_asset", include_in_schema=False)
async def viewer_asset(name: str) -> Response:
    if name not in _ASSETS:
        raise NotFound(f"no asset {name}; the viewer has {', '.join(_ASSETS)}")
    return Response(_asset(name), media_type=_ASSETS[name], headers={"Cache-Control": "max-age=300"})
