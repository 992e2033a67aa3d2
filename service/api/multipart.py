"""The parts of a ``multipart/form-data`` frame body, parsed with python-multipart as the body arrives.

Starlette's ``Request.form()`` spools each file part into an ``UploadFile`` and is read back
asynchronously: ~0.6 ms for a KITTI stereo pair against ~0.25 ms for this direct parse, which also
hands each part over the moment its closing boundary arrives (the left image starts decoding while
the right one is still on the wire)."""

from __future__ import annotations

from collections.abc import Callable

from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, MultipartState, parse_options_header

__all__ = ["MultipartError", "PartsReader"]


class MultipartError(ValueError):
    """The body is not well-formed multipart/form-data."""


class PartsReader:
    """Feed a body chunk by chunk (:meth:`write`), then :meth:`finish` for the named parts' bytes (the
    last of a repeated name; other names are ignored). ``on_part(name, data)`` is called as each named
    part completes."""

    def __init__(self, content_type: str, names: tuple[str, ...],
                 on_part: Callable[[str, bytes], None] | None = None, max_parts: int = 8) -> None:  # fmt: skip
        _, params = parse_options_header(content_type)
        boundary = params.get(b"boundary")
        if not boundary:
            raise MultipartError("the content type has no boundary")
        self.parts: dict[str, bytes] = {}
        wanted = {n.encode(): n for n in names}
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
                part = self.parts[wanted[name]] = b"".join(chunks)
                if on_part is not None:
                    on_part(wanted[name], part)

        self._parser = MultipartParser(
            boundary,
            {"on_part_begin": on_part_begin, "on_header_field": on_header_field, "on_header_value": on_header_value,
             "on_header_end": on_header_end, "on_part_data": on_part_data, "on_part_end": on_part_end},
        )  # fmt: skip

    def write(self, chunk: bytes) -> None:
        try:
            self._parser.write(chunk)
        except MultipartParseError as exc:
            raise MultipartError(str(exc)) from exc

    def finish(self) -> dict[str, bytes]:
        try:
            self._parser.finalize()
        except MultipartParseError as exc:
            raise MultipartError(str(exc)) from exc
        if self._parser.state != MultipartState.END:
            raise MultipartError("the body ends before its closing boundary")
        return self.parts

