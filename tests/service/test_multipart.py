"""The multipart reader on its own: parts handed over as they complete, any chunking of the body."""

from __future__ import annotations

import os

import pytest

from service.api.multipart import MultipartError, PartsReader

BOUNDARY = "b0undary"
CONTENT_TYPE = f"multipart/form-data; boundary={BOUNDARY}"


def body(parts: dict[str, bytes]) -> bytes:
    out = b""
    for name, data in parts.items():
        out += (f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="{name}"; filename="{name}.png"\r\n'
                f"Content-Type: image/png\r\n\r\n").encode() + data + b"\r\n"  # fmt: skip
    return out + f"--{BOUNDARY}--\r\n".encode()


@pytest.mark.parametrize("chunk", [1, 7, 4096, 10**7])
def test_parts_arrive_as_they_complete_whatever_the_chunking(chunk: int) -> None:
    image, right, other = os.urandom(20_000), os.urandom(30_000), b"ignored"
    data = body({"image": image, "other": other, "right": right})
    arrived: list[tuple[str, int]] = []  # (part, bytes written when it was handed over)
    written = 0
    reader = PartsReader(CONTENT_TYPE, ("image", "right"), lambda part, d: arrived.append((part, written)))
    for i in range(0, len(data), chunk):
        written += len(data[i : i + chunk])
        reader.write(data[i : i + chunk])
    parts = reader.finish()
    assert parts == {"image": image, "right": right}
    assert [p for p, _ in arrived] == ["image", "right"]
    if chunk < len(right):  # the left image is handed over before the right one has arrived
        assert arrived[0][1] < data.index(right) + len(right)


def test_malformed_bodies_are_errors() -> None:
    with pytest.raises(MultipartError, match="boundary"):
        PartsReader("multipart/form-data", ("image",))
    data = body({"image": b"x" * 100})
    reader = PartsReader(CONTENT_TYPE, ("image",))
    reader.write(data[:-20])
    with pytest.raises(MultipartError, match="closing boundary"):
        reader.finish()
    with pytest.raises(MultipartError, match="more than 2 parts"):
        PartsReader(CONTENT_TYPE, ("image",), max_parts=2).write(body({"a": b"1", "b": b"2", "c": b"3"}))
