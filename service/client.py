"""A small Python client for both transports: HTTP (``POST …/frames``) and the WebSocket stream.

client = DfvoClient("http://127.0.0.1:8000")
sid = client.create_session({"camera": {...}, "depth": "stereo", "stereo_baseline_m": 0.54})
for result in client.stream(sid, messages):   # or: client.post_frame(sid, message)
    print(result["frame_index"], result["pose"]["translation"])
kitti_text = client.trajectory(sid, "kitti")
"""

from __future__ import annotations

import http.client
import json
import os
import threading
from collections import deque
from collections.abc import Iterable, Iterator
from typing import Any
from urllib.parse import urlencode, urlsplit

import httpx

from service.api.protocol import StreamMessage, encode_message

__all__ = ["DfvoClient", "ServiceResponseError"]


class ServiceResponseError(RuntimeError):
    def __init__(self, status: int, body: Any) -> None:
        super().__init__(f"HTTP {status}: {body}")
        self.status, self.body = status, body


class _FrameConnection:
    """One keep-alive HTTP/1.1 connection for posting frames, on the standard library's http.client:
    a 350 KB frame costs ~1.3 ms less than through httpx on a 2-core machine (measured against a
    do-nothing endpoint). Frames are idempotent (a repeated index gets the same answer), so a frame
    sent on a connection the server had already closed is sent once more on a new one."""

    def __init__(self, base_url: str, headers: dict[str, str], timeout_s: float) -> None:
        url = urlsplit(base_url)
        if url.scheme not in ("http", "https") or not url.hostname:
            raise ValueError(f"not an http(s) URL: {base_url!r}")
        self._cls = http.client.HTTPSConnection if url.scheme == "https" else http.client.HTTPConnection
        self._host, self._port, self._prefix = url.hostname, url.port, url.path.rstrip("/")
        self._headers, self._timeout_s = headers, timeout_s
        self._conn: http.client.HTTPConnection | None = None
        self._lock = threading.Lock()  # one request at a time on the connection

    def post(self, path: str, params: dict[str, Any], body: bytes, content_type: str) -> tuple[int, bytes]:
        target = f"{self._prefix}{path}?{urlencode(params)}"
        headers = {**self._headers, "Content-Type": content_type}
        with self._lock:
            kept, self._conn = self._conn, None
            if kept is not None:
                try:
                    return self._send(kept, target, body, headers)
                except (http.client.RemoteDisconnected, ConnectionResetError, BrokenPipeError):
                    pass  # the server closed the kept connection: once more, on a new one
            return self._send(self._cls(self._host, self._port, timeout=self._timeout_s), target, body, headers)

    def _send(self, conn: http.client.HTTPConnection, target: str, body: bytes,
              headers: dict[str, str]) -> tuple[int, bytes]:  # fmt: skip
        try:
            conn.request("POST", target, body=body, headers=headers)
            response = conn.getresponse()
            data = response.read()
        except BaseException:
            conn.close()
            raise
        if response.will_close:
            conn.close()
        else:
            self._conn = conn
        return response.status, data

    def close(self) -> None:
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None


def _multipart(parts: dict[str, bytes]) -> tuple[bytes, str]:
    """A multipart/form-data body of file parts, and its content type."""
    boundary = os.urandom(16).hex()
    chunks = []
    for name, data in parts.items():
        chunks += [f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"; filename="{name}"\r\n'
                   "Content-Type: application/octet-stream\r\n\r\n".encode(), data, b"\r\n"]  # fmt: skip
    chunks.append(f"--{boundary}--\r\n".encode())
    return b"".join(chunks), f"multipart/form-data; boundary={boundary}"


class DfvoClient:
    def __init__(self, base_url: str, api_key: str | None = None, timeout_s: float = 120.0) -> None:
        self.base_url = base_url.rstrip("/")
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.http = httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout_s)
        self._frames = _FrameConnection(self.base_url, headers, timeout_s)
        self.api_key = api_key

    def close(self) -> None:
        self.http.close()
        self._frames.close()

    def __enter__(self) -> DfvoClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _json(self, response: httpx.Response) -> Any:
        body = response.json() if response.content else None
        if response.status_code >= 400:
            raise ServiceResponseError(response.status_code, body)
        return body

    def create_session(self, body: dict[str, Any]) -> str:
        return str(self._json(self.http.post("/sessions", json=body))["id"])

    def session(self, session_id: str) -> dict[str, Any]:
        return dict(self._json(self.http.get(f"/sessions/{session_id}")))

    def delete_session(self, session_id: str) -> None:
        self._json(self.http.delete(f"/sessions/{session_id}"))

    def post_frame(self, session_id: str, msg: StreamMessage) -> dict[str, Any]:
        """``POST /sessions/{id}/frames``: the image as the raw body, or multipart with a right or depth
        image; raises :class:`ServiceResponseError` for an error answer."""
        params: dict[str, Any] = {"frame_index": msg.frame_index}
        if msg.timestamp is not None:
            params["timestamp"] = msg.timestamp
        if msg.right is None and msg.depth is None:
            body, media = msg.image, "image/png" if msg.image[:4] == b"\x89PNG" else "image/jpeg"
        else:
            parts = {"image": msg.image, "right": msg.right, "depth": msg.depth}
            body, media = _multipart({k: v for k, v in parts.items() if v is not None})
        status, data = self._frames.post(f"/sessions/{session_id}/frames", params, body, media)
        try:
            answer: Any = json.loads(data) if data else None
        except ValueError:  # not the service's JSON (a gateway's error page, say)
            answer = data.decode(errors="replace")
        if status >= 400 or not isinstance(answer, dict):
            raise ServiceResponseError(status, answer)
        return answer

    def trajectory(self, session_id: str, fmt: str = "kitti") -> str:
        response = self.http.get(f"/sessions/{session_id}/trajectory", params={"format": fmt})
        if response.status_code >= 400:
            raise ServiceResponseError(response.status_code, response.text)
        return response.text

    def stream(self, session_id: str, messages: Iterable[StreamMessage], window: int = 2) -> Iterator[dict[str, Any]]:
        """Send frames over the WebSocket with up to ``window`` unanswered; yields each answer in order."""
        from websockets.sync.client import connect

        ws_url = self.base_url.replace("http://", "ws://").replace("https://", "wss://")
        headers = {"Authorization": f"Bearer {self.api_key}"} if self.api_key else None
        # no per-message deflate: frames are JPEG/PNG already
        with connect(f"{ws_url}/sessions/{session_id}/stream", additional_headers=headers, max_size=None,
                     compression=None) as ws:  # fmt: skip
            in_flight: deque[int] = deque()
            for msg in messages:
                ws.send(encode_message(msg))
                in_flight.append(msg.frame_index)
                if len(in_flight) >= window:
                    in_flight.popleft()
                    yield json.loads(ws.recv())
            while in_flight:
                in_flight.popleft()
                yield json.loads(ws.recv())
