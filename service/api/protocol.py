"""The WebSocket frame protocol (v1), shared by the server and the Python client.

A client message is binary::

    offset  size  field
    0       4     magic b"DFV1"
    4       8     frame index, uint64 little-endian
    12      8     timestamp in seconds, float64 little-endian (NaN = none)
    20      1     number of parts P (1–3)
    21      5·P   per part: kind uint8 (0 image, 1 right image, 2 depth image), length uint32 LE
    …             the parts' bytes, in the same order (JPEG or PNG)

The server answers every message with one text message, in order: the frame's result (the same JSON
as ``POST /sessions/{id}/frames``) or ``{"error": code, "detail": …, "frame_index": n}`` for a frame
it rejected (the connection stays open). It reads the next message only after answering, so a fast
sender is held back by TCP flow control and the server's bounded receive queue.

Close codes: 1000 normal, 1003 not a v1 binary message, 1008 missing or wrong API key, 1009 message too
big, 1011 internal error, 4404 unknown session, 4503 store unavailable (reconnect and resume later).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum

__all__ = ["MAGIC", "CloseCode", "ProtocolError", "StreamMessage", "decode_message", "encode_message"]

MAGIC = b"DFV1"
_HEAD = struct.Struct("<4sQdB")
_PART = struct.Struct("<BI")
_KINDS = {0: "image", 1: "right", 2: "depth"}

class CloseCode(IntEnum):
    """Why the server closed a stream (RFC 6455 codes, and 44xx/45xx mirroring the HTTP statuses)."""

    NORMAL = 1000
    UNSUPPORTED = 1003  # not a v1 binary message
    UNAUTHORIZED = 1008  # missing or wrong API key
    TOO_BIG = 1009
    INTERNAL = 1011
    SESSION_NOT_FOUND = 4404
    STORE_UNAVAILABLE = 4503  # reconnect and resume later


class ProtocolError(ValueError):
    """A message that is not a v1 frame message."""


@dataclass(frozen=True)
class StreamMessage:
    frame_index: int
    timestamp: float | None
    image: bytes
    right: bytes | None = None
    depth: bytes | None = None


def encode_message(msg: StreamMessage) -> bytes:
    parts = [(0, msg.image)] + [(k, p) for k, p in ((1, msg.right), (2, msg.depth)) if p is not None]
    stamp = math.nan if msg.timestamp is None else float(msg.timestamp)
    head = _HEAD.pack(MAGIC, msg.frame_index, stamp, len(parts))
    return head + b"".join(_PART.pack(k, len(p)) for k, p in parts) + b"".join(p for _, p in parts)


def decode_message(data: bytes) -> StreamMessage:
    if len(data) < _HEAD.size:
        raise ProtocolError("message shorter than the v1 header")
    magic, index, stamp, n = _HEAD.unpack_from(data, 0)
    if magic != MAGIC:
        raise ProtocolError("not a DFV1 message (bad magic)")
    if not 1 <= n <= 3:
        raise ProtocolError(f"a message has 1 to 3 parts, this one says {n}")
    offset = _HEAD.size
    specs = []
    for _ in range(n):
        if offset + _PART.size > len(data):
            raise ProtocolError("truncated part table")
        kind, length = _PART.unpack_from(data, offset)
        if kind not in _KINDS:
            raise ProtocolError(f"unknown part kind {kind}")
        specs.append((kind, length))
        offset += _PART.size
    parts: dict[str, bytes] = {}
    for kind, length in specs:
        if offset + length > len(data):
            raise ProtocolError("truncated part data")
        parts[_KINDS[kind]] = data[offset : offset + length]
        offset += length
    if offset != len(data):
        raise ProtocolError("trailing bytes after the parts")
    if "image" not in parts:
        raise ProtocolError("the message has no image part")
    return StreamMessage(int(index), None if math.isnan(stamp) else float(stamp), parts["image"],
                         parts.get("right"), parts.get("depth"))  # fmt: skip
