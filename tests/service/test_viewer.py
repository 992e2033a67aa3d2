"""The viewer's event stream and pages, over a real loopback server (server-sent events need one), on the
in-process store and on a real Redis server."""

from __future__ import annotations

import json
from collections.abc import Iterator

import httpx
import numpy as np
import pytest

from service.api.settings import Settings
from service.api.store import MemoryStore, SessionStore
from service.demo import local_service
from tests.service.test_api import CAMERA, stereo_frames  # noqa: F401  (the module's frames fixture)


@pytest.fixture(params=["memory", pytest.param("redis", marks=pytest.mark.redis)])
def store(request: pytest.FixtureRequest) -> SessionStore:
    if request.param == "memory":
        return MemoryStore()
    from service.api.store.redis_store import RedisStore

    return RedisStore(request.getfixturevalue("redis_url"))


def post(c: httpx.Client, sid: str, k: int, png: bytes) -> dict:
    r = c.post(f"/sessions/{sid}/frames", params={"frame_index": k, "timestamp": 0.1 * k}, content=png,
               headers={"content-type": "image/png"})  # fmt: skip
    assert r.status_code == 200, r.text
    return dict(r.json())


def events(lines: Iterator[str], skip: tuple[str, ...] = ("frame",)) -> Iterator[tuple[str, dict]]:
    """(event, data) of a server-sent event stream, comments and the ``skip`` kinds left out (by default the
    newest frame's image, which comes when it is stored: its own test follows it)."""
    kind = ""
    for line in lines:
        if line.startswith("event: "):
            kind = line[7:]
        elif line.startswith("data: ") and kind not in skip:
            yield kind, json.loads(line[6:])


def test_a_late_watcher_gets_the_trajectory_so_far_then_each_pose_then_reset_and_gone(
    store: SessionStore, stereo_frames: list[tuple[bytes, bytes]]  # noqa: F811
) -> None:
    with local_service(store=store) as (url, _), httpx.Client(base_url=url, timeout=30) as c:
        sid = c.post("/sessions", json={"camera": CAMERA}).json()["id"]
        answers = [post(c, sid, k, left) for k, (left, _) in enumerate(stereo_frames[:3])]
        with c.stream("GET", f"/sessions/{sid}/events", params={"poll_s": 0.05}) as r:
            assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
            stream = events(r.iter_lines())
            kind, session = next(stream)
            assert kind == "session" and session["id"] == sid and session["frame_count"] == 3
            caught_up = [next(stream) for _ in range(3)]  # joined late: the frames so far first
            assert [k for k, _ in caught_up] == ["pose"] * 3
            for (_, pose), answer in zip(caught_up, answers, strict=True):
                assert pose["frame_index"] == answer["frame_index"]
                assert pose["method"] == answer["method"] and pose["tracking_state"] == answer["tracking_state"]
                assert np.allclose(pose["position"], [row[3] for row in answer["pose"]["T_w_c"][:3]], atol=1e-12)
                assert pose["pipeline_ms"] > 0 and pose["reason"].startswith(answer["method"])
            live = post(c, sid, 3, stereo_frames[3][0])  # committed while watched: it arrives
            kind, pose = next(stream)
            assert kind == "pose" and pose["frame_index"] == 3 and pose["scale"] == live["scale"]
            assert c.post(f"/sessions/{sid}/reset").status_code == 200
            assert next(stream)[0] == "reset"
            post(c, sid, 0, stereo_frames[0][0])
            kind, pose = next(stream)
            assert kind == "pose" and pose["frame_index"] == 0 and pose["method"] == "initial"
            assert c.delete(f"/sessions/{sid}").status_code == 204
            assert next(stream)[0] == "gone"
            assert next(stream, None) is None  # the stream ends with the session


def test_a_watched_frame_comes_with_its_image_and_correspondences_and_nothing_is_kept_unwatched(
    store: SessionStore, stereo_frames: list[tuple[bytes, bytes]]  # noqa: F811
) -> None:
    import base64

    import cv2

    from service.api.view import MAX_MATCHES, decode_view

    with local_service(store=store) as (url, _), httpx.Client(base_url=url, timeout=30) as c:
        sid = c.post("/sessions", json={"camera": CAMERA}).json()["id"]
        post(c, sid, 0, stereo_frames[0][0])
        post(c, sid, 1, stereo_frames[1][0])
        assert store.view(sid) is None  # nobody watched: no image kept
        with c.stream("GET", f"/sessions/{sid}/events", params={"poll_s": 0.05}) as r:
            stream = events(r.iter_lines(), skip=())
            assert [next(stream)[0] for _ in range(3)] == ["session", "pose", "pose"]  # no frame: none was kept
            answer = post(c, sid, 2, stereo_frames[2][0])
            kinds = []
            for kind, data in stream:  # noqa: B007  (data: the frame event's, after the loop)
                kinds.append(kind)
                if kind == "frame":
                    break
            assert kinds == ["pose", "frame"] and data["frame_index"] == 2
            image = cv2.imdecode(np.frombuffer(base64.b64decode(data["image"].split(",", 1)[1]), np.uint8),
                                 cv2.IMREAD_UNCHANGED)  # fmt: skip
            assert image is not None and image.shape[:2] == (data["height"], data["width"])
            assert image.std() > 5  # the scene, not a blank
            matches = np.array(data["matches"])
            assert 0.8 * MAX_MATCHES <= len(matches) <= min(MAX_MATCHES, answer["diagnostics"]["correspondences"])
            assert ((matches >= 0) & (matches < [data["width"], data["height"]] * 2)).all()
            flow = matches[:, 2:] - matches[:, :2]
            assert np.median(np.linalg.norm(flow, axis=1)) > 0.5  # the drive moves: the points do too
        head, jpeg = decode_view(store.view(sid) or b"")
        assert head["frame_index"] == 2 and jpeg[:2] == b"\xff\xd8"
        assert c.post(f"/sessions/{sid}/reset").status_code == 200
        assert store.view(sid) is None  # a reset drops it
        assert c.delete(f"/sessions/{sid}").status_code == 204


def test_viewer_pages_and_assets_are_served_and_unknowns_are_clear_errors(store: SessionStore) -> None:
    with local_service(store=store) as (url, _), httpx.Client(base_url=url, timeout=30) as c:
        sid = c.post("/sessions", json={"camera": CAMERA}).json()["id"]
        links = c.get(f"/sessions/{sid}").json()["links"]
        assert links["view"] == f"/sessions/{sid}/view" and links["events"] == f"/sessions/{sid}/events"
        page = c.get(links["view"])
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assert f'data-session="{sid}"' in page.text and "/static/viewer.js" in page.text
        assert "http" not in page.text.replace(url, "")  # nothing from another host: it works offline
        index = c.get("/view")
        assert index.status_code == 200 and "fetch(`/sessions" in index.text
        js = c.get("/static/viewer.js")
        assert js.status_code == 200 and js.headers["content-type"].startswith("text/javascript")
        assert "EventSource" in js.text and "window.dfvoViewer" in js.text
        assert c.get("/static/viewer.css").status_code == 200
        missing = c.get("/static/nothing.js")
        assert missing.status_code == 404 and missing.json()["error"] == "not_found"
        for path in ("/sessions/nope/view", "/sessions/nope/events"):
            r = c.get(path)
            assert r.status_code == 404 and r.json()["error"] == "session_not_found"


def test_with_api_keys_a_watcher_sends_its_key_as_a_query_parameter() -> None:
    settings = Settings(api_keys="alpha,beta")
    with local_service(settings=settings, store=MemoryStore()) as (url, _), httpx.Client(base_url=url) as c:
        sid = c.post("/sessions", json={"camera": CAMERA}, headers={"authorization": "Bearer alpha"}).json()["id"]
        assert c.get(f"/sessions/{sid}/view").status_code == 401
        assert c.get(f"/sessions/{sid}/view", params={"access_token": "beta"}).status_code == 404  # not beta's
        assert c.get(f"/sessions/{sid}/view", params={"access_token": "alpha"}).status_code == 200
        with c.stream("GET", f"/sessions/{sid}/events", params={"access_token": "alpha"}) as r:
            assert r.status_code == 200 and next(events(r.iter_lines()))[0] == "session"


def test_unknown_routes_and_methods_answer_in_the_error_shape() -> None:
    from fastapi.testclient import TestClient

    from service.api.app import create_app

    with TestClient(create_app(Settings(), MemoryStore())) as c:
        r = c.get("/no/such/route")
        assert r.status_code == 404 and r.json() == {"error": "not_found", "detail": "Not Found"}
        r = c.put("/healthz")
        assert r.status_code == 405 and r.json()["error"] == "method_not_allowed" and r.headers["allow"] == "GET"
        r = c.options("/sessions/abc")  # two routes share the path: Allow names both (Starlette named one)
        assert r.status_code == 405 and r.headers["allow"] == "DELETE, GET"
        assert c.get("/docs").status_code == 200 and "/static-offline-docs/swagger-ui-bundle.js" in c.get("/docs").text


def test_ground_truth_is_kept_for_the_viewer_and_sent_first(store: SessionStore) -> None:
    poses = [np.eye(4) for _ in range(5)]
    for k, T in enumerate(poses):
        T[2, 3] = 0.9 * k
    kitti = "".join(" ".join(f"{v:.9e}" for v in T[:3].ravel()) + "\n" for T in poses)
    with local_service(store=store) as (url, _), httpx.Client(base_url=url, timeout=30) as c:
        sid = c.post("/sessions", json={"camera": CAMERA}).json()["id"]
        r = c.put(f"/sessions/{sid}/ground_truth", content=kitti, headers={"content-type": "text/plain"})
        assert r.status_code == 200 and r.json() == {"poses": 5}
        bad = c.put(f"/sessions/{sid}/ground_truth", content="1 2 3\n")
        assert bad.status_code == 422 and bad.json()["error"] == "invalid_parameters"
        assert "line 1" in bad.json()["detail"]
        assert c.put("/sessions/nope/ground_truth", content=kitti).status_code == 404
        assert c.post(f"/sessions/{sid}/reset").status_code == 200  # a reset keeps it
        with c.stream("GET", f"/sessions/{sid}/events") as s:
            stream = events(s.iter_lines())
            assert next(stream)[0] == "session"
            kind, truth = next(stream)
        assert kind == "ground_truth" and truth["frame_index"] == [0, 1, 2, 3, 4]
        assert np.allclose([row[11] for row in truth["T_w_c_3x4"]], [0.9 * k for k in range(5)])
        assert c.delete(f"/sessions/{sid}").status_code == 204
        assert store.ground_truth(sid) is None  # gone with the session


def test_a_reset_between_two_looks_is_seen_even_when_the_next_frame_index_is_higher(
    store: SessionStore, stereo_frames: list[tuple[bytes, bytes]]  # noqa: F811
) -> None:
    """The reset and the next frame both land between two of the watcher's looks, and the frame index goes up
    (a client that keeps counting): only the store's reset generation can tell the watcher to start again."""
    import time

    with local_service(store=store) as (url, _), httpx.Client(base_url=url, timeout=30) as c:
        sid = c.post("/sessions", json={"camera": CAMERA}).json()["id"]
        post(c, sid, 0, stereo_frames[0][0])
        with c.stream("GET", f"/sessions/{sid}/events", params={"poll_s": 3.0}) as r:
            stream = events(r.iter_lines())
            assert [next(stream)[0] for _ in range(2)] == ["session", "pose"]
            time.sleep(0.5)  # the watcher has looked once and sleeps for 3 s
            assert c.post(f"/sessions/{sid}/reset").status_code == 200
            post(c, sid, 7, stereo_frames[1][0])  # a new first frame, with a higher index
            kind, _ = next(stream)
            assert kind == "reset"
            kind, pose = next(stream)
            assert kind == "pose" and pose["frame_index"] == 7 and pose["method"] == "initial"
