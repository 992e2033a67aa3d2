"""``POST /sessions/{id}/frames``: one image (raw JPEG/PNG body, or multipart with a right or depth image)."""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Future
from typing import Annotated, Any

from anyio import to_thread
from fastapi import APIRouter, Query, Request, Response

from service.api.decode import FrameUpload
from service.api.deps import ManagerDep, OwnerDep, SettingsDep
from service.api.errors import InvalidFrame, PayloadTooLarge, UnsupportedMedia
from service.api.multipart import MultipartError, PartsReader
from service.api.schemas import FramePublic, error_responses

router = APIRouter(prefix="/sessions", tags=["frames"])

_IMAGE_TYPES = ("image/jpeg", "image/png")
_BODY_DOC = {
    "requestBody": {
        "required": True,
        "content": {
            "image/jpeg": {"schema": {"type": "string", "format": "binary"}},
            "image/png": {"schema": {"type": "string", "format": "binary"}},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["image"],
                    "properties": {
                        "image": {"type": "string", "format": "binary"},
                        "right": {"type": "string", "format": "binary"},
                        "depth": {"type": "string", "format": "binary"},
                    },
                }
            },
        },
    }
}


async def read_body(request: Request, limit: int, sink: Callable[[bytes], None] | None = None) -> bytes:
    """The body (or, with ``sink``, each chunk handed to it as it arrives); 413 past ``limit`` bytes."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise PayloadTooLarge(f"the body has {declared} bytes, the limit is {limit}")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise PayloadTooLarge(f"the body exceeds the limit of {limit} bytes")
        if sink is None:
            chunks.append(chunk)
        else:
            sink(chunk)
    return b"".join(chunks)


@router.post("/{session_id}/frames", operation_id="post_frame", openapi_extra=_BODY_DOC, response_model=FramePublic,
             responses=error_responses(401, 404, 409, 413, 415, 422, 429, 503))  # fmt: skip
async def post_frame(
    session_id: str,
    request: Request,
    manager: ManagerDep,
    settings: SettingsDep,
    owner: OwnerDep,
    frame_index: Annotated[int, Query(ge=0, le=2**53, description="strictly increasing per session")],
    timestamp: Annotated[float | None, Query(allow_inf_nan=False, description="seconds")] = None,
) -> Response:
    received_at = time.perf_counter()  # the service's overhead counts reading and parsing the body
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    right = depth = None
    decoding: dict[str, Future[Any]] = {}
    if media in _IMAGE_TYPES:
        image = await read_body(request, settings.max_body_bytes)
    elif media == "multipart/form-data":
        # parsed as it arrives: each part starts decoding once its closing boundary is in
        def arrived(part: str, data: bytes) -> None:
            decoding[part] = manager.decode(part, data)

        try:
            reader = PartsReader(request.headers["content-type"], ("image", "right", "depth"), arrived)
            await read_body(request, settings.max_body_bytes, reader.write)
            parts = reader.finish()
        except MultipartError as exc:
            raise InvalidFrame(f"malformed multipart body: {exc}") from exc
        if "image" not in parts:
            raise InvalidFrame("the multipart body needs a file part 'image'")
        image, right, depth = parts["image"], parts.get("right"), parts.get("depth")
    else:
        raise UnsupportedMedia(f"content type {media or 'none'} is not image/jpeg, image/png or multipart/form-data")
    upload = manager.receive(FrameUpload(frame_index, timestamp, image, right, depth, received_at, decoding))
    result = await to_thread.run_sync(manager.process, session_id, upload, owner)
    # serialised once, here: returning the model would have FastAPI validate it again (~1 ms a frame)
    return Response(result.model_dump_json(), media_type="application/json")
