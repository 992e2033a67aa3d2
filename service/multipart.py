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
    header: list[bytes] = [b"", b""]  # field, value of the header being read
    name: list[bytes | None] = [None]
    chunks: list[bytes] = []
    count = [0]

    def on_part_begin() -> None:
        count[0] += 1
        if count[0] > max_parts:
            raise MultipartError(f"more than {max_parts} parts")
        name[0] = None
        chunks.clear()

    def on_header_field(data: bytes, start: int, end: int) -> None:
        header[0] += data[start:end]

    def on_header_value(data: bytes, start: int, end: int) -> None:
        header[1] += data[start:end]

    def on_header_end() -> None:
        if header[0].lower() == b"content-disposition":
            name[0] = parse_options_header(header[1])[1].get(b"name")
        header[0] = header[1] = b""

    def on_part_data(data: bytes, start: int, end: int) -> None:
        if name[0] in wanted:
            chunks.append(data[start:end])

    def on_part_end() -> None:
        if name[0] in wanted:
            parts[wanted[name[0]]] = b"".join(chunks)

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
