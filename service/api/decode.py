"""Frames as they arrive: the upload, its images decoding from the moment their bytes are in, and the
core's :class:`~dfvo_core.Frame` checked against the session's options."""

from __future__ import annotations

import time
from collections.abc import Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from dfvo_core import Frame
from dfvo_core.frames import image_u8
from models.recipe import DepthKind
from service.api.errors import InvalidFrame
from service.api.schemas import SessionCreate

__all__ = ["Decoder", "Decoding", "FrameUpload", "decode_image"]

Decoding = Mapping[str, "Future[NDArray[Any]]"]  # part (image, right, depth) → its image, being decoded
_PARTS = {"image": "image", "right": "right image", "depth": "depth image"}  # part → how errors name it


@dataclass(frozen=True)
class FrameUpload:
    frame_index: int
    timestamp: float | None
    image: bytes
    right: bytes | None = None
    depth: bytes | None = None
    received_at: float = field(default_factory=time.perf_counter)  # the moment all its bytes were in
    # set by Decoder.receive: the decodes already running (else building the frame starts them)
    decoding: Decoding | None = field(default=None, repr=False, compare=False)


def decode_image(data: bytes, what: str, max_pixels: int, depth: bool = False) -> NDArray[Any]:
    """Decode JPEG/PNG bytes; a clear error for empty, corrupt, truncated or oversized images."""
    if not data:
        raise InvalidFrame(f"{what} is empty")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InvalidFrame(f"{what} cannot be decoded (corrupt, truncated or not JPEG/PNG)")
    image = np.asarray(image)
    if image.shape[0] * image.shape[1] > max_pixels:
        raise InvalidFrame(f"{what} has {image.shape[1]}x{image.shape[0]} pixels, more than the limit {max_pixels}")
    if depth:
        if image.ndim != 2:
            raise InvalidFrame(f"{what} must be a single-channel depth image")
        return image
    return image_u8(image)


class Decoder:
    """Decodes a frame's parts in two threads of its own (OpenCV releases the GIL: PNG inflate, most of a
    decode, runs beside the request's other work); :meth:`close` shuts them down."""

    def __init__(self, max_pixels: int, threads: int = 2) -> None:
        self.max_pixels = max_pixels
        self._executor = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="dfvo-decode")

    def decode(self, part: str, data: bytes) -> Future[NDArray[Any]]:
        """Start decoding one part of a frame (``image``, ``right`` or ``depth``)."""
        return self._executor.submit(decode_image, data, _PARTS[part], self.max_pixels, part == "depth")

    def receive(self, upload: FrameUpload) -> FrameUpload:
        """The upload with all its images decoding (those already started kept): routes call this the
        moment a frame's bytes are in, so decoding runs beside the hop to a worker thread and the store
        round trips. Errors surface when the frame is built; a frame of an unknown session costs a
        decode (~3-9 ms of CPU), never the pipeline."""
        started = upload.decoding or {}
        parts = {"image": upload.image, "right": upload.right, "depth": upload.depth}
        decoding = {part: started[part] if part in started else self.decode(part, data)
                    for part, data in parts.items() if data is not None}  # fmt: skip
        return replace(upload, decoding=decoding)

    def frame(self, upload: FrameUpload, request: SessionCreate) -> Frame:
        """The decoded frame, with the parts and sizes the session's options need."""
        decoding = self.receive(upload).decoding
        assert decoding is not None
        if request.depth is DepthKind.STEREO and upload.right is None:
            raise InvalidFrame("this session has depth 'stereo': send the right image as multipart part 'right'")
        image = decoding["image"].result()
        right = depth = None
        if request.depth is DepthKind.STEREO:
            right = decoding["right"].result()
            if right.shape[:2] != image.shape[:2]:
                raise InvalidFrame(
                    f"right image is {right.shape[1]}x{right.shape[0]}, left is {image.shape[1]}x{image.shape[0]}"
                )
        if request.depth is DepthKind.IMAGE:
            if upload.depth is None:
                raise InvalidFrame("this session has depth 'image': send the depth image as multipart part 'depth'")
            depth = decoding["depth"].result().astype(np.float32) / request.depth_scale
        cam = request.camera
        if image.shape[:2] != (cam.height, cam.width):
            raise InvalidFrame(
                f"image is {image.shape[1]}x{image.shape[0]}, the session's camera is {cam.width}x{cam.height}"
            )
        return Frame(upload.frame_index, image, upload.timestamp, right, depth)

    def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)
