"""The parts of a ``multipart/form-data`` frame body, parsed in memory with python-multipart.

Starlette's ``Request.form()`` spools each file part into an ``UploadFile`` and is read back
asynchronously: ~0.6 ms for a KITTI stereo pair against ~0.25 ms for this direct parse of a body the
route has already read whole (its size limit applies before parsing)."""

from __future__ import annotations

from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, MultipartState, parse_options_header

__all__ = ["MultipartError", "parse_parts"]


class MultipartError(ValueError):
    """The body is not well-formed multipart/form-data."""


def parse_parts(body: bytes, content_type: str, names: tuple[str, ...], max_parts: int = 8) -> dict[str, bytes]:
    """The named parts' bytes (the last of a repeated name; other names are ignored)."""
    _, params = parse_options_header(content_type)
    boundary = params.get(b"boundary")
    if not boundary:
        raise MultipartError("the content type has no boundary")
    wanted = {n.encode(): n for n in names}
    parts: dict[str, bytes] = {}
    field = value = b""  # the header being read
    name: bytes | None = None  # of the part being read
    chunks: list[bytes] = []
    count = 0

    def on_part_begin() -> None:
        nonlocal name, count
        count += 1
        if count > max_parts:
            raise MultipartError(f"more than {max_parts} parts")
        name = None
        chunks.clear()

    def on_header_field(data: bytes, start: int, end: int) -> None:
        nonlocal field
        field += data[start:end]

    def on_header_value(data: bytes, start: int, end: int) -> None:
        nonlocal value
        value += data[start:end]

    def on_header_end() -> None:
        nonlocal field, value, name
        if field.lower() == b"content-disposition":
            name = parse_options_header(value)[1].get(b"name")
        field = value = b""

    def on_part_data(data: bytes, start: int, end: int) -> None:
        if name in wanted:
            chunks.append(data[start:end])

    def on_part_end() -> None:
        if name in wanted:
            parts[wanted[name]] = b"".join(chunks)

    parser = MultipartParser(
        boundary,
        {"on_part_begin": on_part_begin, "on_header_field": on_header_field, "on_header_value": on_header_value,
         "on_header_end": on_header_end, "on_part_data": on_part_data, "on_part_end": on_part_end},
    )  # fmt: skip
    try:
        parser.write(body)
        parser.finalize()
    except MultipartParseError as exc:
        raise MultipartError(str(exc)) from exc
    if parser.state != MultipartState.END:
        raise MultipartError("the body ends before its closing boundary")
    return parts
