"""A Redis that dies under the service: every route answers 503 with Retry-After (or, for what needs no
store, goes on), never a 500; when it is back, the service is too. A real redis-server process."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import pytest
from fastapi.testclient import TestClient

from dfvo_core.synthetic import StreetScene, street_trajectory
from service.api.app import create_app
from service.api.settings import Settings
from service.demo import DEMO_CAMERA
from tests.conftest import RedisServer

CAMERA = {"fx": DEMO_CAMERA.fx, "fy": DEMO_CAMERA.fy, "cx": DEMO_CAMERA.cx, "cy": DEMO_CAMERA.cy,
          "width": DEMO_CAMERA.width, "height": DEMO_CAMERA.height}  # fmt: skip


@pytest.mark.redis
def test_every_route_answers_503_while_redis_is_down(redis_binary: str, tmp_path: Path) -> None:
    from service.api.store.redis_store import RedisStore

    server = RedisServer(redis_binary, tmp_path)
    server.start()
    scene = StreetScene(seed=7)
    pngs = [cv2.imencode(".png", scene.render(DEMO_CAMERA, T)[0])[1].tobytes()
            for T in street_trajectory(3, step_m=0.8, seed=7)]  # fmt: skip
    try:
        with TestClient(create_app(Settings(workers=0), RedisStore(server.url)), raise_server_exceptions=False) as c:
            sid = c.post("/sessions", json={"camera": CAMERA, "depth": "none"}).json()["id"]
            for k in range(2):
                r = c.post(f"/sessions/{sid}/frames", params={"frame_index": k}, content=pngs[k],
                           headers={"content-type": "image/png"})  # fmt: skip
                assert r.status_code == 200, r.text
            assert [s["id"] for s in c.get("/sessions").json()] == [sid]
            server.stop()  # killed: the service's connections now fail

            png = {"content": pngs[2], "headers": {"content-type": "image/png"}}
            calls: dict[str, Callable[[], Any]] = {
                "list sessions": lambda: c.get("/sessions"),
                "create session": lambda: c.post("/sessions", json={"camera": CAMERA}),
                "read session": lambda: c.get(f"/sessions/{sid}"),
                "trajectory json": lambda: c.get(f"/sessions/{sid}/trajectory"),
                "trajectory kitti": lambda: c.get(f"/sessions/{sid}/trajectory", params={"format": "kitti"}),
                "reset": lambda: c.post(f"/sessions/{sid}/reset"),
                "delete": lambda: c.delete(f"/sessions/{sid}"),
                "frame": lambda: c.post(f"/sessions/{sid}/frames", params={"frame_index": 2}, **png),
                "readyz": lambda: c.get("/readyz"),
            }
            for name, call in calls.items():
                r = call()
                assert r.status_code == 503, (name, r.status_code, r.text)
                assert int(r.headers["retry-after"]) > 0, name
                if name != "readyz":
                    assert r.json()["error"] == "store_unavailable", (name, r.json())
            assert c.get("/readyz").json()["store"] == "down"
            with c.websocket_connect(f"/sessions/{sid}/stream") as ws:  # named close code, not a crash
                assert ws.receive()["code"] == 4503
            # what needs no store goes on
            assert c.get("/healthz").status_code == 200
            assert c.get("/models").status_code == 200
            assert c.get("/metrics").status_code == 200

            server.start()  # back (empty: it kept nothing on disk): the service answers again
            assert c.get("/readyz").status_code == 200
            assert c.get(f"/sessions/{sid}").status_code == 404
            assert c.post("/sessions", json={"camera": CAMERA}).status_code == 201
    finally:
        server.stop()


@pytest.mark.redis
def test_a_frame_in_flight_when_redis_dies_does_not_keep_its_session_busy_after_the_restart(
    redis_binary: str, tmp_path: Path
) -> None:
    """Redis killed (SIGKILL) while replica A holds a session's lock, then restarted from its append-only
    file, which still has the lock (60 s expiry): A releases what it could not, as soon as Redis answers,
    and replica B's next frame of that session is answered within 5 s. Nothing acknowledged is lost."""
    import time

    from service.api.store.redis_store import RedisStore

    server = RedisServer(redis_binary, tmp_path, args=("--appendonly", "yes", "--appendfsync", "always"))
    server.start()
    scene = StreetScene(seed=7)
    pngs = [cv2.imencode(".png", scene.render(DEMO_CAMERA, T)[0])[1].tobytes()
            for T in street_trajectory(3, step_m=0.8, seed=7)]  # fmt: skip
    png = {"headers": {"content-type": "image/png"}}
    store_a, store_b = RedisStore(server.url), RedisStore(server.url)
    try:
        with (
            TestClient(create_app(Settings(workers=0), store_a), raise_server_exceptions=False) as a,
            TestClient(create_app(Settings(workers=0, lock_timeout_s=10), store_b), raise_server_exceptions=False) as b,
        ):
            sid = a.post("/sessions", json={"camera": CAMERA, "depth": "none"}).json()["id"]
            acked = [a.post(f"/sessions/{sid}/frames", params={"frame_index": k}, content=pngs[k], **png).json()
                     for k in range(2)]  # fmt: skip
            with store_a.frame(sid, 5.0):  # A's frame holds the lock when Redis dies
                assert server.proc is not None
                server.proc.kill()
                server.proc.wait(10)
                server.proc = None
            assert store_a.unreleased_locks() == 1  # what it owes the store
            r = a.post(f"/sessions/{sid}/frames", params={"frame_index": 2}, content=pngs[2], **png)
            assert r.status_code == 503  # not acknowledged
            server.start()  # the same port and folder: the AOF brings the session back, and the lock
            restarted = time.monotonic()
            r = b.post(f"/sessions/{sid}/frames", params={"frame_index": 2}, content=pngs[2], **png)
            waited = time.monotonic() - restarted
            assert r.status_code == 200, r.text
            assert waited < 5.0, f"the next frame waited {waited:.1f} s after the restart"
            assert store_a.unreleased_locks() == 0
            kept = b.get(f"/sessions/{sid}/trajectory").json()
            assert [k["frame_index"] for k in kept] == [0, 1, 2]
            assert [k["pose"] for k in kept[:2]] == [x["pose"] for x in acked]
    finally:
        server.stop()
