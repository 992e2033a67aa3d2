"""What the viewer shows of the newest frame: its working image (JPEG) and the correspondences the tracker
selected on it, kept in the store only while someone watches the session.

Stored as one blob: a little-endian uint32 header length, the JSON header (frame index, the image's size,
the correspondences as ``[x_ref, y_ref, x_cur, y_cur]`` in its pixels, at most ``MAX_MATCHES`` spread over
the selection), then the JPEG bytes. The viewer's event carries the header and the image as a data URL.
"""

from __future__ import annotations

import base64
import json
import struct
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from dfvo_core.types import Correspondences

__all__ = ["MAX_MATCHES", "VIEW_TTL_S", "WATCH_TTL_S", "decode_view", "encode_view", "view_event"]

MAX_MATCHES = 300  # of the ~2000 selected: enough to see the flow field, ~10 KB of JSON
VIEW_TTL_S = 60  # a view outlives its frame by this much at most
WATCH_TTL_S = 15  # a viewer renews its mark every few seconds; a closed page stops costing after this
_QUALITY = 80
_HEAD = struct.Struct("<I")


def encode_view(frame_index: int, image_work: NDArray[np.uint8], corr: Correspondences | None) -> bytes:
    ok, jpeg = cv2.imencode(".jpg", image_work, [cv2.IMWRITE_JPEG_QUALITY, _QUALITY])
    if not ok:
        raise ValueError("the working image could not be encoded as JPEG")
    matches: list[list[float]] = []
    if corr is not None and len(corr):
        picked = corr.spread(MAX_MATCHES)
        both = np.round(np.hstack([picked.kp_ref_n2, picked.kp_cur_n2]), 1)
        matches = both.tolist()
    h, w = image_work.shape[:2]
    head = json.dumps({"frame_index": frame_index, "width": w, "height": h, "matches": matches},
                      separators=(",", ":")).encode()  # fmt: skip
    return _HEAD.pack(len(head)) + head + jpeg.tobytes()


def decode_view(data: bytes) -> tuple[dict[str, Any], bytes]:
    """(the header, the JPEG bytes) of a stored view."""
    if len(data) < _HEAD.size:
        raise ValueError("a stored view is shorter than its header")
    (n,) = _HEAD.unpack_from(data)
    head = json.loads(data[_HEAD.size : _HEAD.size + n])
    return dict(head), data[_HEAD.size + n :]


def view_event(data: bytes) -> dict[str, Any]:
    """The viewer's ``frame`` event: the header and the image as a data URL."""
    head, jpeg = decode_view(data)
    return head | {"image": "data:image/jpeg;base64," + base64.b64encode(jpeg).decode()}
