"""A small Python client for both transports: HTTP (``POST …/frames``) and the WebSocket stream.

client = DfvoClient("http://127.0.0.1:8000")
sid = client.create_session({"camera": {...}, "depth": "stereo", "stereo_baseline_m": 0.54})
for result in client.stream(sid, messages):   # or: client.post_frame(sid, message)
    print(result["frame_index"], result["pose"]["translation"])
kitti_text = client.trajectory(sid, "kitti")
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Iterable, Iterator
from typing import Any

import httpx

from service.protocol import StreamMessage, encode_message

__all__ = ["DfvoClient", "ServiceResponseError"]


class ServiceResponseError(RuntimeError):
    def __init__(self, status: int, body: Any) -> None:
        super().__init__(f"HTTP {status}: {body}")
        self.status, self.body = status, body


class DfvoClient:
    def __init__(self, base_url: str, api_key: str | None = None, timeout_s: float = 120.0) -> None:
        self.base_url = base_url.rstrip("/")
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.http = httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout_s)
        self.api_key = api_key

    def close(self) -> None:
        self.http.close()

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
        params: dict[str, Any] = {"frame_index": msg.frame_index}
        if msg.timestamp is not None:
            params["timestamp"] = msg.timestamp
        url = f"/sessions/{session_id}/frames"
        if msg.right is None and msg.depth is None:
            media = "image/png" if msg.image[:4] == b"\x89PNG" else "image/jpeg"
            response = self.http.post(url, params=params, content=msg.image, headers={"content-type": media})
        else:
            files = {"image": ("image", msg.image)}
            if msg.right is not None:
                files["right"] = ("right", msg.right)
            if msg.depth is not None:
                files["depth"] = ("depth", msg.depth)
            response = self.http.post(url, params=params, files=files)
        return dict(self._json(response))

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
