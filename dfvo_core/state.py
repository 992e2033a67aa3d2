"""Tracker state as an explicit value with a versioned bytes encoding (no pickle).

Layout of a segment: ``b"DFVO-STATE"``, a format byte, a 4-byte little-endian header length, a JSON
header, then the arrays named in the header, raw or zlib-compressed (per array), in header order. An
encoded value is one segment or several back to back (a store may write a state's bulk early and
append the rest): decoding merges their arrays and meta, in order.
"""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dfvo_core.errors import StateError

__all__ = ["TrackerState", "decode_arrays", "encode_arrays"]

_MAGIC = b"DFVO-STATE"
_VERSION = 1
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class TrackerState:
    """Everything the tracker needs from the past to process the next frame."""

    frame_index: int = -1  # last processed frame; -1 before the first
    timestamp: float | None = None
    T_w_ref: F64 = field(default_factory=lambda: np.eye(4))  # (4,4) pose of the last frame
    T_ref_prev: F64 = field(default_factory=lambda: np.eye(4))  # (4,4) last relative motion
    t_direction: F64 = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))  # (3,) last unit translation
    scale: float | None = None  # last metric scale
    scale_log_var: float | None = None  # variance of log(scale) where a filter keeps it ([scale] relative_sigma)
    depth_ref_hw: NDArray[np.float32] | None = None  # valid metric depth of the last frame (0 = invalid)
    mono_depth_ref_hw: NDArray[np.float32] | None = None  # triangulated depth, trajectory units (no sensor)
    # with a depth network's scale filter: the last frame's triangulated depth at every stride-th pixel
    # (⌈H/stride⌉, ⌈W/stride⌉), float16, trajectory units ([scale] relative_depth_stride)
    scale_depth_ref_hw: NDArray[np.float16] | None = None

    @property
    def reference_depth_hw(self) -> NDArray[np.float32] | None:
        """The depth PnP lifts the reference frame's points with: metric, else monocular triangulated."""
        return self.depth_ref_hw if self.depth_ref_hw is not None else self.mono_depth_ref_hw

    @property
    def started(self) -> bool:
        return self.frame_index >= 0

    def to_bytes(self) -> bytes:
        meta, arrays = self.to_parts()
        return encode_arrays(meta, arrays)

    @classmethod
    def from_bytes(cls, data: bytes) -> TrackerState:
        return cls.from_parts(*decode_arrays(data))

    def to_parts(self) -> tuple[dict[str, Any], dict[str, NDArray[Any]]]:
        """(JSON-able meta, named arrays): for embedding in a larger encoded value."""
        meta = {
            "frame_index": self.frame_index,
            "timestamp": self.timestamp,
            "T_w_ref": self.T_w_ref.tolist(),
            "T_ref_prev": self.T_ref_prev.tolist(),
            "t_direction": self.t_direction.tolist(),
            "scale": self.scale,
            "scale_log_var": self.scale_log_var,
        }
        arrays = {
            name: value
            for name, value in (("depth_ref_hw", self.depth_ref_hw), ("mono_depth_ref_hw", self.mono_depth_ref_hw),
                                ("scale_depth_ref_hw", self.scale_depth_ref_hw))
            if value is not None
        }
        return meta, arrays

    @classmethod
    def from_parts(cls, meta: dict[str, Any], arrays: dict[str, NDArray[Any]]) -> TrackerState:
        try:
            return cls(
                frame_index=int(meta["frame_index"]),
                timestamp=None if meta["timestamp"] is None else float(meta["timestamp"]),
                T_w_ref=np.array(meta["T_w_ref"], dtype=np.float64).reshape(4, 4),
                T_ref_prev=np.array(meta["T_ref_prev"], dtype=np.float64).reshape(4, 4),
                t_direction=np.array(meta["t_direction"], dtype=np.float64).reshape(3),
                scale=None if meta["scale"] is None else float(meta["scale"]),
                scale_log_var=None if meta.get("scale_log_var") is None else float(meta["scale_log_var"]),
                depth_ref_hw=arrays.get("depth_ref_hw"),
                mono_depth_ref_hw=arrays.get("mono_depth_ref_hw"),
                scale_depth_ref_hw=arrays.get("scale_depth_ref_hw"),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise StateError(f"tracker state is incomplete: {exc}") from exc


def encode_arrays(meta: dict[str, Any], arrays: dict[str, NDArray[Any]], compress: bool = False) -> bytes:
    """Encode a JSON-able dict and named arrays; ``compress`` trades ~3 ms per depth map for ~½ the size."""
    blobs = []
    specs = []
    for name, value in arrays.items():
        arr = np.ascontiguousarray(value)
        raw = arr.tobytes()
        blob = zlib.compress(raw, 1) if compress else raw
        specs.append({"name": name, "dtype": arr.dtype.str, "shape": list(arr.shape), "nbytes": len(blob),
                      "codec": "zlib" if compress else "raw"})  # fmt: skip
        blobs.append(blob)
    header = json.dumps({"version": _VERSION, "meta": meta, "arrays": specs}).encode()
    return _MAGIC + struct.pack("<BI", _VERSION, len(header)) + header + b"".join(blobs)


def decode_arrays(data: bytes) -> tuple[dict[str, Any], dict[str, NDArray[Any]]]:
    """Inverse of :func:`encode_arrays` (of one or more segments back to back); raises
    :class:`StateError` on anything malformed."""
    meta: dict[str, Any] = {}
    arrays: dict[str, NDArray[Any]] = {}
    offset = 0
    while True:
        offset = _decode_segment(data, offset, meta, arrays)
        if offset == len(data):
            return meta, arrays


def _decode_segment(data: bytes, offset: int, meta: dict[str, Any], arrays: dict[str, NDArray[Any]]) -> int:
    """Decode the segment at ``offset`` into ``meta`` and ``arrays``; returns where it ends."""
    head = offset + len(_MAGIC) + 5
    if len(data) < head or not data.startswith(_MAGIC, offset):
        raise StateError("not a dfvo state (bad magic)" if offset == 0 else "corrupt dfvo state: trailing bytes")
    version, hlen = struct.unpack("<BI", data[head - 5 : head])
    if version != _VERSION:
        raise StateError(f"unsupported state version {version}")
    try:
        header = json.loads(data[head : head + hlen])
        offset = head + hlen
        for spec in header["arrays"]:
            blob = data[offset : offset + spec["nbytes"]]
            if len(blob) != spec["nbytes"]:
                raise ValueError(f"array {spec['name']!r} is cut short")
            offset += spec["nbytes"]
            payload = zlib.decompress(blob) if spec.get("codec", "zlib") == "zlib" else blob
            arr = np.frombuffer(payload, dtype=np.dtype(spec["dtype"]))
            arrays[spec["name"]] = arr.reshape(spec["shape"]).copy()
        meta.update(header["meta"])
    except (ValueError, KeyError, TypeError, AttributeError, zlib.error) as exc:
        raise StateError(f"corrupt dfvo state: {exc}") from exc
    return offset
