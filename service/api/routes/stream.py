"""``WS /sessions/{id}/stream``: frames in, one pose message per frame out, in order (service/protocol.py)."""

from __future__ import annotations

import asyncio
import json

from anyio import to_thread
from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from service.api.decode import FrameUpload
from service.api.deps import get_manager, get_owner, get_settings
from service.api.errors import ServiceError, SessionNotFound, StoreUnavailable, Unauthorized
from service.api.protocol import CloseCode, ProtocolError, decode_message

router = APIRouter(tags=["stream"])


@router.websocket("/sessions/{session_id}/stream")
async def stream(websocket: WebSocket, session_id: str) -> None:
    manager = get_manager(websocket)
    settings = get_settings(websocket)
    await websocket.accept()
    try:
        owner = get_owner(websocket)
    except Unauthorized as exc:
        await websocket.close(CloseCode.UNAUTHORIZED, exc.message[:120])
        return
    try:
        await to_thread.run_sync(manager.request_of, session_id, owner)
    except SessionNotFound as exc:
        await websocket.close(CloseCode.SESSION_NOT_FOUND, exc.message[:120])
        return
    except StoreUnavailable as exc:
        await websocket.close(CloseCode.STORE_UNAVAILABLE, exc.message[:120])
        return
    # a reader measures each frame ahead (inference in a worker while the previous frame's geometry
    # runs) and queues it; the loop below answers in order. The bounded queue holds the sender back.
    queue: asyncio.Queue[FrameUpload | tuple[int, str] | None] = asyncio.Queue(maxsize=2)

    async def reader() -> None:
        while True:
            try:
                message = await websocket.receive()
            except (WebSocketDisconnect, RuntimeError):
                await queue.put(None)
                return
            if message["type"] == "websocket.disconnect":
                await queue.put(None)
                return
            data = message.get("bytes")
            if data is None:
                await queue.put((CloseCode.UNSUPPORTED, "send binary DFV1 messages"))
                return
            if len(data) > settings.max_body_bytes:
                await queue.put((CloseCode.TOO_BIG, f"messages are limited to {settings.max_body_bytes} bytes"))
                return
            try:
                msg = decode_message(data)
            except ProtocolError as exc:
                await queue.put((CloseCode.UNSUPPORTED, str(exc)[:120]))
                return
            # decoding starts now, while earlier frames are still processed
            upload = manager.receive(FrameUpload(msg.frame_index, msg.timestamp, msg.image, msg.right, msg.depth))
            if manager.measures_ahead(session_id):  # look-ahead needs a pool; without one, no thread hop
                await to_thread.run_sync(manager.prefetch, session_id, upload, owner)
            await queue.put(upload)

    reading = asyncio.create_task(reader())
    try:
        while True:
            item = await queue.get()
            if item is None:
                return
            if isinstance(item, tuple):
                await websocket.close(item[0], item[1])
                return
            try:
                result = await to_thread.run_sync(manager.process, session_id, item, owner)
            except (SessionNotFound, StoreUnavailable) as exc:
                await websocket.send_text(json.dumps({"error": exc.code, "detail": exc.message,
                                                      "frame_index": item.frame_index}))  # fmt: skip
                code = CloseCode.SESSION_NOT_FOUND if isinstance(exc, SessionNotFound) else CloseCode.STORE_UNAVAILABLE
                await websocket.close(code, exc.message[:120])
                return
            except ServiceError as exc:
                await websocket.send_text(json.dumps({"error": exc.code, "detail": exc.message,
                                                      "frame_index": item.frame_index}))  # fmt: skip
                continue
            await websocket.send_text(result.model_dump_json())
    finally:
        reading.cancel()
