"""The WebSocket protocol, the client and a real service process killed and restarted mid-stream."""

from __future__ import annotations

import json
import signal
import socket
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.api.protocol import CloseCode, ProtocolError, StreamMessage, decode_message, encode_message
from service.api.settings import Settings
from service.api.store import MemoryStore
from service.bench.service import start_service
from service.client import DfvoClient
from service.demo import DEMO_BASELINE_M, DEMO_CAMERA, render_demo_sequence
from service.io.trajectory import read_trajectory

BODY = {
    "camera": {"fx": DEMO_CAMERA.fx, "fy": DEMO_CAMERA.fy, "cx": DEMO_CAMERA.cx, "cy": DEMO_CAMERA.cy,
               "width": DEMO_CAMERA.width, "height": DEMO_CAMERA.height},
    "depth": "stereo", "stereo_baseline_m": DEMO_BASELINE_M,
}  # fmt: skip


@pytest.fixture(scope="module")
def demo_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return render_demo_sequence(tmp_path_factory.mktemp("stream") / "seq", frames=10)


@pytest.fixture(scope="module")
def demo(demo_root: Path) -> list[StreamMessage]:
    root = demo_root
    return [
        StreamMessage(k, 0.1 * k, (root / "image_0" / f"{k:06d}.png").read_bytes(),
                      (root / "image_1" / f"{k:06d}.png").read_bytes())
        for k in range(10)
    ]  # fmt: skip


def test_protocol_round_trip_and_errors() -> None:
    msg = StreamMessage(7, None, b"abc", b"right", None)
    assert decode_message(encode_message(msg)) == msg
    data = encode_message(StreamMessage(1, 2.5, b"x", None, b"dd"))
    assert decode_message(data).depth == b"dd" and decode_message(data).timestamp == 2.5
    for bad in (b"", b"XXXX" + data[4:], data[:-1], data + b"!"):
        with pytest.raises(ProtocolError):
            decode_message(bad)


def test_websocket_answers_every_frame_in_order(demo: list[StreamMessage]) -> None:
    with TestClient(create_app(Settings(), MemoryStore())) as c:
        sid = c.post("/sessions", json=BODY).json()["id"]
        with c.websocket_connect(f"/sessions/{sid}/stream") as ws:
            for msg in demo[:5]:
                ws.send_bytes(encode_message(msg))
            answers = [json.loads(ws.receive_text()) for _ in range(5)]
            assert [a["frame_index"] for a in answers] == list(range(5))
            assert answers[3]["metric"] and answers[3]["method"] == "essential"
            ws.send_bytes(encode_message(StreamMessage(2, None, demo[2].image, demo[2].right)))
            assert json.loads(ws.receive_text())["replayed"]  # idempotent
            ws.send_bytes(encode_message(StreamMessage(9, None, b"not an image", demo[2].right)))
            err = json.loads(ws.receive_text())
            assert err["error"] == "invalid_frame" and err["frame_index"] == 9  # the connection stays open
            ws.send_bytes(encode_message(demo[5]))
            assert json.loads(ws.receive_text())["frame_index"] == 5
            ws.send_text("hello")
            closed = ws.receive()
            assert closed["type"] == "websocket.close" and closed["code"] == CloseCode.UNSUPPORTED
        assert demo[6].right is not None
        files = {"image": ("l.png", demo[6].image, "image/png"), "right": ("r.png", demo[6].right, "image/png")}
        http = c.post(f"/sessions/{sid}/frames", params={"frame_index": 6}, files=files)
        assert http.json()["frame_index"] == 6
        with c.websocket_connect("/sessions/unknown/stream") as ws:
            assert ws.receive()["code"] == CloseCode.SESSION_NOT_FOUND


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.parametrize("tracker", [{}, {"map": {"enabled": True}}], ids=["front-end", "local-map"])
def test_killed_service_resumes_where_it_stopped(demo: list[StreamMessage], redis_url: str,
                                                 tracker: dict[str, Any]) -> None:  # fmt: skip
    """SIGKILL mid-stream, a new process on the same Redis: the session goes on with the same poses (with
    the local map, the map is in the checkpoint)."""
    url = redis_url  # the session's private server, emptied for this test
    port = _free_port()
    body = BODY | {"tracker": tracker}
    proc = start_service(port, url)
    try:
        with DfvoClient(f"http://127.0.0.1:{port}") as c:
            straight_id = c.create_session(body)
            straight = list(c.stream(straight_id, demo))
            sid = c.create_session(body)
            first = list(c.stream(sid, demo[:6]))
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    proc = start_service(port, url)
    try:
        with DfvoClient(f"http://127.0.0.1:{port}") as c:
            assert c.session(sid)["last_frame_index"] == 5
            rest = list(c.stream(sid, demo[6:]))
            traj = read_trajectory(c.trajectory(sid, "kitti"))
            ref = read_trajectory(c.trajectory(straight_id, "kitti"))
    finally:
        proc.terminate()
        proc.wait(10)
    assert [r["frame_index"] for r in first + rest] == list(range(10))
    for a, b in zip(straight, first + rest, strict=True):
        assert np.allclose(a["pose"]["T_w_c"], b["pose"]["T_w_c"], atol=1e-12)
    assert len(traj) == 10 and all(np.allclose(x.T_w_c, y.T_w_c) for x, y in zip(traj, ref, strict=True))


def test_client_posts_frames_on_one_connection_across_a_service_restart(
    demo: list[StreamMessage], redis_url: str
) -> None:
    """POST through the client gives the WebSocket's poses; an error answer is a ServiceResponseError;
    the same client goes on after the service was killed and restarted (its connection died)."""
    from service.client import ServiceResponseError

    url = redis_url  # the session's private server, emptied for this test
    port = _free_port()
    client = DfvoClient(f"http://127.0.0.1:{port}")
    proc = start_service(port, url)
    try:
        over_ws = list(client.stream(client.create_session(BODY), demo))
        sid = client.create_session(BODY)
        posted = [client.post_frame(sid, m) for m in demo[:5]]
        with pytest.raises(ServiceResponseError) as err:
            client.post_frame(sid, StreamMessage(5, None, b"not an image", demo[5].right))
        assert err.value.status == 422 and err.value.body["error"] == "invalid_frame"
        assert client.post_frame(sid, demo[4])["replayed"]
        mono = client.create_session({"camera": BODY["camera"]})  # one image: a raw PNG body
        assert client.post_frame(mono, StreamMessage(0, None, demo[0].image))["frame_index"] == 0
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    proc = start_service(port, url)
    try:
        posted += [client.post_frame(sid, m) for m in demo[5:]]
    finally:
        proc.terminate()
        proc.wait(10)
        client.close()
    assert [p["frame_index"] for p in posted] == list(range(10))
    for a, b in zip(over_ws, posted, strict=True):
        assert np.allclose(a["pose"]["T_w_c"], b["pose"]["T_w_c"], atol=1e-12)


def test_inference_workers_with_lookahead_give_the_same_trajectory(demo: list[StreamMessage]) -> None:
    requests: list[int] = []

    def run(workers: int) -> list[dict]:
        app = create_app(Settings(workers=workers), MemoryStore())
        with TestClient(app) as c:
            sid = c.post("/sessions", json=BODY).json()["id"]
            with c.websocket_connect(f"/sessions/{sid}/stream") as ws:
                for msg in demo[:2]:  # two frames in flight: the second is measured ahead
                    ws.send_bytes(encode_message(msg))
                answers = [json.loads(ws.receive_text())]
                for msg in demo[2:6]:
                    ws.send_bytes(encode_message(msg))
                    answers.append(json.loads(ws.receive_text()))
                answers.append(json.loads(ws.receive_text()))
            requests.extend(pool._next_id for pool in app.state.manager.frames._pools.values())
        return answers

    inline, pooled = run(0), run(1)
    assert requests == [6]  # each frame measured once: ahead, never again when it is processed
    assert [a["frame_index"] for a in pooled] == list(range(6))
    for a, b in zip(inline, pooled, strict=True):
        assert np.allclose(a["pose"]["T_w_c"], b["pose"]["T_w_c"], atol=1e-12)
    assert "depth" in pooled[3]["timings_ms"] and "flow" in pooled[3]["timings_ms"]


def files(m: StreamMessage) -> dict[str, tuple[str, bytes, str]]:
    assert m.right is not None
    return {"image": ("l.png", m.image, "image/png"), "right": ("r.png", m.right, "image/png")}


def test_redis_restarted_mid_stream_loses_nothing_acknowledged(
    demo: list[StreamMessage], redis_binary: str, tmp_path: Path
) -> None:
    """Killed and restarted: a server of its own (not the session's), durable in its own folder."""
    from service.api.store.redis_store import RedisStore
    from tests.conftest import RedisServer

    redis = RedisServer(redis_binary, tmp_path, ("--appendonly", "yes", "--appendfsync", "always"))
    redis.start()
    try:
        with TestClient(create_app(Settings(), RedisStore(redis.url))) as c:
            sid = c.post("/sessions", json=BODY).json()["id"]
            acked = [c.post(f"/sessions/{sid}/frames", params={"frame_index": k}, files=files(demo[k])).json()
                     for k in range(4)]  # fmt: skip
            redis.stop()
            down = c.post(f"/sessions/{sid}/frames", params={"frame_index": 4}, files=files(demo[4]))
            assert (
                down.status_code == 503 and down.json()["error"] == "store_unavailable" and down.headers["retry-after"]
            )
            assert c.get("/readyz").status_code == 503
            redis.start()  # on the same port: the append-only file brings back what was acknowledged
            assert c.get("/readyz").status_code == 200
            again = c.post(f"/sessions/{sid}/frames", params={"frame_index": 3}, files=files(demo[3])).json()
            assert again["replayed"] and again["pose"] == acked[3]["pose"]
            rest = [c.post(f"/sessions/{sid}/frames", params={"frame_index": k}, files=files(demo[k])).json()
                    for k in range(4, 7)]  # fmt: skip
    finally:
        redis.stop()
    with TestClient(create_app(Settings(), MemoryStore())) as ref:
        rid = ref.post("/sessions", json=BODY).json()["id"]
        expected = [ref.post(f"/sessions/{rid}/frames", params={"frame_index": k}, files=files(demo[k])).json()
                    for k in range(7)]  # fmt: skip
    for a, b in zip(expected, acked + rest, strict=True):
        assert np.allclose(a["pose"]["T_w_c"], b["pose"]["T_w_c"], atol=1e-12)


def test_the_local_map_over_the_websocket_is_dfvo_run_bit_for_bit(
    demo: list[StreamMessage], demo_root: Path, tmp_path: Path
) -> None:
    """With the local map, the streamed answers are ``dfvo run --map``'s poses, each keyframe's answer
    carries the adjustment's revisions, and the refined trajectory is the one ``dfvo run`` writes."""
    from service.cli import main

    out = tmp_path / "run.txt"
    assert main(["run", str(demo_root), "--out", str(out), "--depth", "stereo", "--map", "--quiet",
                 "--format", "kitti"]) == 0  # fmt: skip
    offline, offline_refined = read_trajectory(out), read_trajectory(tmp_path / "run.refined.txt")
    body = BODY | {"tracker": {"map": {"enabled": True}}}
    with TestClient(create_app(Settings(), MemoryStore())) as c:
        sid = c.post("/sessions", json=body).json()["id"]
        with c.websocket_connect(f"/sessions/{sid}/stream") as ws:
            for msg in demo:
                ws.send_bytes(encode_message(msg))
            answers = [json.loads(ws.receive_text()) for _ in demo]
        refined = read_trajectory(c.get(f"/sessions/{sid}/trajectory", params={"format": "kitti",
                                                                             "kind": "refined"}).text)  # fmt: skip
        online = read_trajectory(c.get(f"/sessions/{sid}/trajectory", params={"format": "kitti"}).text)
        assert c.get(f"/sessions/{sid}/trajectory", params={"kind": "sideways"}).status_code == 422
    assert answers[0]["keyframe"] and any(a["revisions"] for a in answers)
    for a, e in zip(answers, offline, strict=True):
        assert np.allclose(np.array(a["pose"]["T_w_c"]), e.T_w_c, atol=1e-9)
    for x, y in zip(refined, offline_refined, strict=True):
        assert np.allclose(x.T_w_c, y.T_w_c, atol=1e-9)
    assert any(not np.allclose(x.T_w_c, y.T_w_c, atol=1e-9) for x, y in zip(refined, online, strict=True))
