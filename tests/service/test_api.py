"""The HTTP API through the test client, on the in-process store and on a real Redis server."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from dfvo_core.synthetic import StreetScene, street_trajectory
from service.api.app import create_app
from service.api.settings import Settings
from service.api.store import MemoryStore, SessionStore
from service.api.store.redis_keys import key
from service.demo import DEMO_BASELINE_M, DEMO_CAMERA
from service.io.trajectory import read_trajectory

if TYPE_CHECKING:
    from service.api.store.redis_store import RedisStore

CAMERA = {"fx": DEMO_CAMERA.fx, "fy": DEMO_CAMERA.fy, "cx": DEMO_CAMERA.cx, "cy": DEMO_CAMERA.cy,
          "width": DEMO_CAMERA.width, "height": DEMO_CAMERA.height}  # fmt: skip


@pytest.fixture(scope="module")
def stereo_frames() -> list[tuple[bytes, bytes]]:
    scene = StreetScene(seed=4)
    offset = np.eye(4)
    offset[0, 3] = DEMO_BASELINE_M
    out = []
    for T in street_trajectory(8, step_m=0.9, seed=4):
        left = cv2.imencode(".png", scene.render(DEMO_CAMERA, T)[0])[1].tobytes()
        right = cv2.imencode(".png", scene.render(DEMO_CAMERA, T @ offset)[0])[1].tobytes()
        out.append((left, right))
    return out


@pytest.fixture
def redis_store(redis_url: str) -> RedisStore:
    """A store on the session's private Redis server (tests/conftest.py), emptied for this test."""
    from service.api.store.redis_store import RedisStore

    return RedisStore(redis_url)


@pytest.fixture(params=["memory", pytest.param("redis", marks=pytest.mark.redis)])
def store(request: pytest.FixtureRequest) -> SessionStore:
    if request.param == "memory":
        return MemoryStore()
    from service.api.store.redis_store import RedisStore

    return RedisStore(request.getfixturevalue("redis_url"))


def client_for(store: SessionStore, **settings: float) -> TestClient:
    return TestClient(create_app(Settings(**settings), store))


def post_png(c: TestClient, sid: str, k: int, png: bytes) -> dict:
    r = c.post(f"/sessions/{sid}/frames", params={"frame_index": k, "timestamp": 0.1 * k}, content=png,
               headers={"content-type": "image/png"})  # fmt: skip
    assert r.status_code == 200, r.text
    return r.json()


def post_stereo(c: httpx.Client, sid: str, k: int, pair: tuple[bytes, bytes]) -> dict:
    """A stereo frame, to a TestClient or to a served app (a TestClient is an httpx.Client)."""
    files = {"image": ("l.png", pair[0], "image/png"), "right": ("r.png", pair[1], "image/png")}
    r = c.post(f"/sessions/{sid}/frames", params={"frame_index": k, "timestamp": 0.1 * k}, files=files)
    assert r.status_code == 200, r.text
    return r.json()


def test_session_lifecycle_and_frames(store: SessionStore, stereo_frames: list[tuple[bytes, bytes]]) -> None:
    with client_for(store) as c:
        r = c.post("/sessions", json={"camera": CAMERA})
        assert r.status_code == 201 and r.headers["location"] == f"/sessions/{r.json()['id']}"
        sid = r.json()["id"]
        results = [post_png(c, sid, k, left) for k, (left, _) in enumerate(stereo_frames[:4])]
        assert results[0]["method"] == "initial" and results[0]["tracking_state"] == "initialising"
        assert all(r["method"] == "essential" and r["tracking_state"] == "tracking" for r in results[1:])
        for answer in results:  # every answer says which model gave the pose and why, with E's evidence
            assert answer["diagnostics"]["reason"].startswith(f"{answer['method']}: ")
        assert all(a["diagnostics"]["t_sigma_deg"] > 0 and a["diagnostics"]["parallax_px"] > 0 for a in results[1:])
        t = results[1]["timings_ms"]  # the service's own share beside the pipeline's wall time
        assert t["service_pipeline"] > 0 and 0 <= t["service_commit"] <= t["service_overhead"]
        # the default model set: scale from the shipped depth network, whose metres are not confirmed yet
        # (too few frames have seen the ground: dfvo_core.metric_check)
        assert results[2]["scale_source"] == "depth" and results[2]["metric_verdict"] == "uncertain"
        assert not results[2]["metric"] and 0 < results[2]["diagnostics"]["scale_confidence"] < 1
        # the network's scale went through the scale filter: both its inputs are in the answer, and stored
        d2 = results[2]["diagnostics"]
        assert d2["scale_network"] > 0 and d2["scale_relative"] > 0
        stored = c.get(f"/sessions/{sid}/trajectory").json()[2]["diagnostics"]
        assert (stored["scale_network"], stored["scale_relative"]) == (d2["scale_network"], d2["scale_relative"])
        again = post_png(c, sid, 2, stereo_frames[2][0])
        assert again["replayed"] and again["pose"] == results[2]["pose"]
        same = {k: v for k, v in again.items() if k not in ("timings_ms", "replayed")}
        assert same == {k: v for k, v in results[2].items() if k not in ("timings_ms", "replayed")}
        info = c.get(f"/sessions/{sid}").json()
        assert info["frame_count"] == 4 and info["last_frame_index"] == 3 and info["state"] == "tracking"
        assert info["model_set"] == "default" and info["depth"] == "model" and info["flow"] == "model"
        kitti = c.get(f"/sessions/{sid}/trajectory", params={"format": "kitti"}).text
        assert len(read_trajectory(kitti)) == 4
        tum = read_trajectory(c.get(f"/sessions/{sid}/trajectory", params={"format": "tum"}).text)
        assert tum[3].timestamp == pytest.approx(0.3)
        assert len(c.get(f"/sessions/{sid}/trajectory").json()) == 4
        assert c.post(f"/sessions/{sid}/reset").json()["frame_count"] == 0
        assert post_png(c, sid, 0, stereo_frames[0][0])["method"] == "initial"
        assert c.delete(f"/sessions/{sid}").status_code == 204
        assert c.get(f"/sessions/{sid}").status_code == 404


def test_monocular_without_depth_has_relative_scale(store: SessionStore,
                                                   stereo_frames: list[tuple[bytes, bytes]]) -> None:
    with client_for(store) as c:
        sid = c.post("/sessions", json={"camera": CAMERA, "depth": "none"}).json()["id"]
        results = [post_png(c, sid, k, left) for k, (left, _) in enumerate(stereo_frames[:3])]
        assert results[2]["scale_source"] == "relative" and not results[2]["metric"]


def test_model_sets_by_name_only(store: SessionStore) -> None:
    with client_for(store) as c:
        sets = {m["name"]: m for m in c.get("/models").json()}
        assert sets["default"]["depth"] == "dfvo-depth-s-v1.onnx" and sets["default"]["flow"] == "dis"
        assert sets["kitti-nc"]["depth"] == "dfvo-depth-s-v1.onnx"
        assert sets["open"]["depth"] == "dfvo-depth-open-v1.onnx"
        assert "/" not in json.dumps(list(sets.values()))  # names, never server paths
        r = c.post("/sessions", json={"camera": CAMERA, "model_set": "nope"})
        assert r.status_code == 422 and "unknown model set 'nope'" in r.json()["detail"]
        r = c.post("/sessions", json={"camera": CAMERA, "model_set": "../../etc"})
        assert r.status_code == 422


def test_stereo_session_is_metric(store: SessionStore, stereo_frames: list[tuple[bytes, bytes]]) -> None:
    with client_for(store) as c:
        sid = c.post(
            "/sessions", json={"camera": CAMERA, "depth": "stereo", "stereo_baseline_m": DEMO_BASELINE_M}
        ).json()["id"]
        results = [post_stereo(c, sid, k, pair) for k, pair in enumerate(stereo_frames)]
        truth = street_trajectory(8, step_m=0.9, seed=4)
        est = np.array(results[-1]["pose"]["translation"])
        gt = (np.linalg.inv(truth[0]) @ truth[-1])[:3, 3]
        assert results[-1]["metric"] and np.linalg.norm(est - gt) < 0.05


def test_bad_input_gets_clear_errors(store: SessionStore, stereo_frames: list[tuple[bytes, bytes]]) -> None:
    png = stereo_frames[0][0]
    with client_for(store, max_body_bytes=200_000) as c:
        sid = c.post("/sessions", json={"camera": CAMERA}).json()["id"]
        url = f"/sessions/{sid}/frames"

        def post(content: bytes, media: str = "image/png", **params: float) -> tuple[int, dict]:
            r = c.post(url, params={"frame_index": 5, **params}, content=content, headers={"content-type": media})
            return r.status_code, r.json()

        assert post(b"\x89PNG broken")[0] == 422
        assert post(png[: len(png) // 3])[0] == 422  # truncated
        assert post(b"")[0] == 422
        assert post(b"text", "text/plain") == (415, post(b"text", "text/plain")[1])
        assert post(b"0" * 300_000)[0] == 413
        small = cv2.imencode(".png", np.zeros((20, 30), np.uint8))[1].tobytes()
        code, body = post(small)
        assert code == 422 and "30x20" in body["detail"]
        assert (
            c.post(url, params={"frame_index": -1}, content=png, headers={"content-type": "image/png"}).status_code
            == 422
        )
        assert c.post(url, content=png, headers={"content-type": "image/png"}).status_code == 422  # no frame_index
        assert post_png(c, sid, 5, png)["method"] == "initial"
        r = c.post(url, params={"frame_index": 4}, content=png, headers={"content-type": "image/png"})
        assert r.status_code == 409 and r.json()["error"] == "frame_out_of_order"
        assert c.post("/sessions/missing/frames", params={"frame_index": 0}, content=png,
                      headers={"content-type": "image/png"}).status_code == 404  # fmt: skip
        assert c.post("/sessions", json={"camera": {**CAMERA, "fx": -1}}).status_code == 422
        assert c.post("/sessions", json={"camera": CAMERA, "depth": "stereo"}).status_code == 422
        assert (
            c.post("/sessions", json={"camera": CAMERA, "tracker": {"keypoints": {"num_points": 0}}}).status_code == 422
        )
        stereo = c.post("/sessions", json={"camera": CAMERA, "depth": "stereo", "stereo_baseline_m": 0.5}).json()["id"]
        r = c.post(
            f"/sessions/{stereo}/frames", params={"frame_index": 0}, content=png, headers={"content-type": "image/png"}
        )
        assert r.status_code == 422 and "right" in r.json()["detail"]


def test_malformed_multipart_bodies(store: SessionStore, stereo_frames: list[tuple[bytes, bytes]]) -> None:
    """Truncated, without a boundary, without an image part: 422 with the reason; well-formed: 200."""
    with client_for(store) as c:
        options = {"camera": CAMERA, "depth": "stereo", "stereo_baseline_m": 0.5}
        stereo = c.post("/sessions", json=options).json()["id"]
        pair = {"image": ("l.png", stereo_frames[1][0], "image/png"), "right": ("r.png", stereo_frames[1][1])}
        request = c.build_request("POST", f"/sessions/{stereo}/frames", params={"frame_index": 1}, files=pair)
        body, media = request.read(), request.headers["content-type"]
        for content, kind, why in (
            (body[:-40], media, "closing boundary"),
            (body, "multipart/form-data", "boundary"),
            (body.replace(b'name="image"', b'name="other"'), media, "needs a file part 'image'"),
        ):
            r = c.post(f"/sessions/{stereo}/frames", params={"frame_index": 1}, content=content,
                       headers={"content-type": kind})  # fmt: skip
            assert r.status_code == 422 and why in r.json()["detail"], (why, r.text)
        r = c.post(f"/sessions/{stereo}/frames", params={"frame_index": 1}, content=body,
                   headers={"content-type": media})  # fmt: skip
        assert r.status_code == 200 and r.json()["frame_index"] == 1


def test_frame_commit_is_fenced_by_the_lock(redis_store: RedisStore, stereo_frames: list[tuple[bytes, bytes]]) -> None:
    """A holder whose lock expired (and was taken by another replica) cannot commit: nothing is
    written and the client is told to send the frame again; the lock and the newest record come in
    one round trip, the commit releases the lock."""
    from service.api.store.base import LockLostError, PoseRecord

    store = redis_store
    with client_for(store) as c:
        sid = c.post("/sessions", json={"camera": CAMERA}).json()["id"]
        first = post_png(c, sid, 0, stereo_frames[0][0])
    record = store.last(sid)
    assert record is not None and record.frame_index == 0
    later = PoseRecord(1, 0.1, record.pose_3x4, dict(first, frame_index=1), record.relative_3x4)
    with store.frame(sid, timeout_s=1.0) as txn:
        assert txn.last is not None and txn.last.frame_index == 0
        with pytest.raises(TimeoutError), store.frame(sid, timeout_s=0.1):  # a second holder waits, gives up
            pass
        store.r.set(key(sid, "lock"), "someone-else")  # our lock expired and another replica took it
        with pytest.raises(LockLostError):
            txn.commit(later, b"state", 60)
    assert store.last(sid).frame_index == 0 and store.state(sid) != b"state"  # type: ignore[union-attr]
    assert store.r.get(key(sid, "lock")) == b"someone-else"  # not released by the loser
    store.r.delete(key(sid, "lock"))
    store.r.script_flush()  # what a restarted Redis forgets: the commit loads its script again
    with store.frame(sid, timeout_s=1.0) as txn:
        txn.commit(later, b"state", 60)
    assert store.last(sid).frame_index == 1 and store.state(sid) == b"state"  # type: ignore[union-attr]
    assert store.r.get(key(sid, "lock")) is None and store.r.ttl(key(sid, "meta")) > 0
    assert sorted(store.r.keys(key(sid, "*"))) == [key(sid, k).encode() for k in ("meta", "state", "traj")]


def test_staged_checkpoint_becomes_the_state_only_with_its_commit(
    store: SessionStore, stereo_frames: list[tuple[bytes, bytes]]
) -> None:
    """A frame's checkpoint bulk is staged while it is tracked and appended to by the commit; a frame
    that fails after staging, or whose lock was lost, leaves nothing of it."""
    from dfvo_core import OdometryState
    from service.api.store.base import LockLostError, PoseRecord
    from service.api.store.redis_store import RedisStore

    with client_for(store) as c:
        sid = c.post("/sessions", json={"camera": CAMERA}).json()["id"]
        post_png(c, sid, 0, stereo_frames[0][0])
        second = post_png(c, sid, 1, stereo_frames[1][0])
    before = store.state(sid)
    assert before is not None and OdometryState.from_bytes(before).tracker.frame_index == 1  # staged + rest
    record = store.last(sid)
    assert record is not None
    later = PoseRecord(2, 0.2, record.pose_3x4, dict(second, frame_index=2), record.relative_3x4)
    with pytest.raises(RuntimeError), store.frame(sid, timeout_s=1.0) as txn:
        txn.stage(b"bulk of a frame that fails")
        raise RuntimeError("tracking failed")
    assert store.state(sid) == before and store.last(sid).frame_index == 1  # type: ignore[union-attr]
    with store.frame(sid, timeout_s=1.0) as txn:
        txn.stage(b"bulk+")
        assert store.state(sid) == before  # invisible until the commit
        pending = txn.send_commit(later, b"rest", 60)  # sent; the caller goes on, then waits
        pending.wait()
    assert store.state(sid) == b"bulk+rest" and store.last(sid).frame_index == 2  # type: ignore[union-attr]
    if isinstance(store, RedisStore):
        keys = [key(sid, k).encode() for k in ("meta", "state", "traj")]
        assert sorted(store.r.keys(key(sid, "*"))) == keys
        lost = PoseRecord(3, 0.3, record.pose_3x4, dict(second, frame_index=3), record.relative_3x4)
        for send in (True, False):
            with store.frame(sid, timeout_s=1.0) as txn:
                txn.stage(b"bulk of a frame whose lock expired")
                store.r.set(key(sid, "lock"), "someone-else")
                with pytest.raises(LockLostError):
                    txn.send_commit(lost, b"rest", 60).wait() if send else txn.commit(lost, b"rest", 60, staged=True)
            store.r.delete(key(sid, "lock"))
            assert sorted(store.r.keys(key(sid, "*"))) == keys and store.state(sid) == b"bulk+rest"
        store.r.script_flush()  # a restarted Redis forgot the script: the sent commit loads it, commits
        with store.frame(sid, timeout_s=1.0) as txn:
            txn.stage(b"bulk2+")
            txn.send_commit(lost, b"rest", 60).wait()
        assert store.state(sid) == b"bulk2+rest" and store.last(sid).frame_index == 3  # type: ignore[union-attr]
        assert sorted(store.r.keys(key(sid, "*"))) == keys
        # every connection the commits took went back to the pool
        assert not store.r.connection_pool._in_use_connections


def test_frame_lock_reads_the_metadata_and_refuses_unknown_sessions(store: SessionStore) -> None:
    """Taking a frame's lock reads the session's metadata in the same round trip; a session that was
    never created or was deleted is refused at once (no wait for a lock) and holds nothing after."""
    import time

    from service.api.store.base import SessionMissingError
    from service.api.store.redis_store import RedisStore

    with client_for(store) as c:
        sid = c.post("/sessions", json={"camera": CAMERA}).json()["id"]
        with store.frame(sid, timeout_s=1.0) as txn:
            assert txn.meta["request"]["camera"]["fx"] == CAMERA["fx"] and txn.last is None
            start = time.monotonic()
            with pytest.raises(SessionMissingError), store.frame("f" * 32, timeout_s=5.0):
                pass
            assert time.monotonic() - start < 1.0
        assert c.delete(f"/sessions/{sid}").status_code == 204
        with pytest.raises(SessionMissingError), store.frame(sid, timeout_s=5.0):
            pass
        r = c.post(f"/sessions/{sid}/frames", params={"frame_index": 0}, content=b"\x89PNG",
                   headers={"content-type": "image/png"})  # fmt: skip
        assert r.status_code == 404 and r.json()["error"] == "session_not_found"
    if isinstance(store, RedisStore):
        assert store.r.keys(key(sid, "*")) == [] and store.r.keys(key("f" * 32, "*")) == []


def test_sessions_left_to_expire_are_dropped_from_the_process(stereo_frames: list[tuple[bytes, bytes]]) -> None:
    """What a process keeps of a session never deleted goes once it has been idle for the TTL; the
    session itself (still in the store) carries on from the store."""
    from service.api.decode import FrameUpload
    from service.api.manager import SessionManager
    from service.api.schemas import SessionCreate

    now = [1000.0]
    manager = SessionManager(MemoryStore(), Settings(session_ttl_s=10), clock=lambda: now[0])
    request = SessionCreate.model_validate({"camera": CAMERA})
    sid = manager.create(request)
    first = manager.process(sid, FrameUpload(0, None, stereo_frames[0][0]))
    caches = (manager.frames._pipelines, manager.frames._states, manager.sessions._options, manager.sessions._used)
    assert all(sid in c for c in caches)
    now[0] += 30.0  # idle for longer than the TTL
    assert all(sid in c for c in caches)  # swept at most once a minute
    now[0] += 31.0
    other = manager.create(request)  # any use of the manager sweeps
    assert not any(sid in c for c in caches) and other in manager.frames._pipelines
    second = manager.process(sid, FrameUpload(1, None, stereo_frames[1][0]))
    assert second.frame_index == 1 and first.frame_index == 0 and not second.replayed
    manager.close()


def test_session_limit(store: SessionStore) -> None:
    with client_for(store, max_sessions=1) as c:
        assert c.post("/sessions", json={"camera": CAMERA}).status_code == 201
        r = c.post("/sessions", json={"camera": CAMERA})
        assert r.status_code == 429 and r.headers["retry-after"]


@pytest.mark.parametrize("tracker", [{}, {"map": {"enabled": True}}], ids=["front-end", "local-map"])
def test_restart_and_replicas_continue_the_same_trajectory(
    redis_url: str, stereo_frames: list[tuple[bytes, bytes]], tracker: dict[str, Any]
) -> None:
    """A new process and a second replica go on with the session from its Redis checkpoint (with the
    local map, the map is part of it): the same poses as one process straight through."""
    from service.api.store.redis_store import RedisStore

    store = RedisStore(redis_url)
    body = {"camera": CAMERA, "depth": "stereo", "stereo_baseline_m": DEMO_BASELINE_M, "tracker": tracker}
    with client_for(store) as c:
        sid = c.post("/sessions", json=body).json()["id"]
        straight = [post_stereo(c, sid, k, p) for k, p in enumerate(stereo_frames)]
    with client_for(RedisStore(redis_url)) as first:
        sid2 = first.post("/sessions", json=body).json()["id"]
        for k in range(4):
            post_stereo(first, sid2, k, stereo_frames[k])
    # the first process is gone; a new one (and a second replica) take turns on the same session
    with client_for(RedisStore(redis_url)) as a, client_for(RedisStore(redis_url)) as b:
        resumed = [post_stereo(a if k % 2 else b, sid2, k, stereo_frames[k]) for k in range(4, 8)]
        traj = read_trajectory(a.get(f"/sessions/{sid2}/trajectory", params={"format": "kitti"}).text)
    for s, r in zip(straight[4:], resumed, strict=True):
        assert np.allclose(s["pose"]["T_w_c"], r["pose"]["T_w_c"], atol=1e-9)
    assert len(traj) == 8
    if tracker:  # the map did run in the service: its poses are not the front end's
        with client_for(RedisStore(redis_url)) as c:
            sid3 = c.post("/sessions", json=body | {"tracker": {}}).json()["id"]
            front = [post_stereo(c, sid3, k, p) for k, p in enumerate(stereo_frames)]
        assert any(not np.allclose(f["pose"]["T_w_c"], s["pose"]["T_w_c"], atol=1e-6)
                   for f, s in zip(front, straight, strict=True))  # fmt: skip


def test_a_network_sessions_scale_filter_resumes_from_redis(
    redis_url: str, stereo_frames: list[tuple[bytes, bytes]]
) -> None:
    """With the depth network the scale filter runs, and its state (the carried depth, the variance) is part
    of the checkpoint: a new process and a second replica give the same poses as one process straight through."""
    from service.api.store.redis_store import RedisStore

    with client_for(RedisStore(redis_url)) as c:
        sid = c.post("/sessions", json={"camera": CAMERA}).json()["id"]
        straight = [post_png(c, sid, k, left) for k, (left, _) in enumerate(stereo_frames)]
    assert all(a["diagnostics"]["scale_relative"] is not None for a in straight[2:])  # the filter ran
    with client_for(RedisStore(redis_url)) as first:
        sid2 = first.post("/sessions", json={"camera": CAMERA}).json()["id"]
        for k in range(4):
            post_png(first, sid2, k, stereo_frames[k][0])
    with client_for(RedisStore(redis_url)) as a, client_for(RedisStore(redis_url)) as b:
        resumed = [post_png(a if k % 2 else b, sid2, k, stereo_frames[k][0]) for k in range(4, 8)]
    for s, r in zip(straight[4:], resumed, strict=True):
        assert s["pose"]["T_w_c"] == r["pose"]["T_w_c"] and s["scale"] == r["scale"]  # bit for bit
        assert s["diagnostics"]["scale_relative"] == r["diagnostics"]["scale_relative"]


def test_dead_redis_is_a_503_and_readyz_says_so(stereo_frames: list[tuple[bytes, bytes]]) -> None:
    from service.api.store.redis_store import RedisStore

    with client_for(RedisStore("redis://127.0.0.1:1/0")) as c:  # nothing listens on port 1
        assert c.get("/readyz").status_code == 503
        r = c.post("/sessions", json={"camera": CAMERA})
        assert r.status_code == 503 and r.json()["error"] == "store_unavailable" and r.headers["retry-after"]


def test_openapi_json_is_current() -> None:
    import json

    committed = Path(__file__).resolve().parents[2] / "openapi.json"
    current = create_app(Settings(), MemoryStore()).openapi()
    assert committed.is_file(), "run: dfvo openapi --out openapi.json"
    assert json.loads(committed.read_text()) == current, "openapi.json is stale: run dfvo openapi --out openapi.json"
    ids = [op["operationId"] for path in current["paths"].values() for op in path.values()]
    assert len(ids) == len(set(ids)) and "post_frame" in ids


def test_metrics(stereo_frames: list[tuple[bytes, bytes]]) -> None:
    with client_for(MemoryStore()) as c:
        sid = c.post("/sessions", json={"camera": CAMERA}).json()["id"]
        for k in range(3):
            post_png(c, sid, k, stereo_frames[k][0])
        post_png(c, sid, 1, stereo_frames[1][0])
        c.post(
            f"/sessions/{sid}/frames", params={"frame_index": 9}, content=b"x", headers={"content-type": "image/png"}
        )
        text = c.get("/metrics").text
    assert 'dfvo_frames_total{method="essential",state="tracking"} 2.0' in text
    assert "dfvo_frames_replayed_total 1.0" in text and 'dfvo_frames_rejected_total{code="invalid_frame"} 1.0' in text
    assert 'dfvo_stage_seconds_count{stage="essential"} 2.0' in text and "dfvo_active_sessions 1.0" in text


def test_api_keys_own_their_sessions(stereo_frames: list[tuple[bytes, bytes]]) -> None:
    with TestClient(create_app(Settings(api_keys="alpha,beta"), MemoryStore())) as c:
        assert c.post("/sessions", json={"camera": CAMERA}).status_code == 401
        bad = {"Authorization": "Bearer nope"}
        assert c.post("/sessions", json={"camera": CAMERA}, headers=bad).json()["error"] == "unauthorized"
        alpha, beta = {"Authorization": "Bearer alpha"}, {"Authorization": "Bearer beta"}
        sid = c.post("/sessions", json={"camera": CAMERA}, headers=alpha).json()["id"]
        assert c.get(f"/sessions/{sid}", headers=alpha).status_code == 200
        assert c.get(f"/sessions/{sid}", headers=beta).status_code == 404  # not "forbidden": no existence leak
        assert [s["id"] for s in c.get("/sessions", headers=alpha).json()] == [sid]
        assert c.get("/sessions", headers=beta).json() == []  # another key's sessions are not listed
        r = c.post(f"/sessions/{sid}/frames", params={"frame_index": 0}, content=stereo_frames[0][0],
                   headers={**beta, "content-type": "image/png"})  # fmt: skip
        assert r.status_code == 404
        assert c.delete(f"/sessions/{sid}", headers=beta).status_code == 404
        with c.websocket_connect(f"/sessions/{sid}/stream") as ws:
            assert ws.receive()["code"] == 1008
        assert c.get("/healthz").status_code == 200  # probes stay open


def test_frame_rate_limit_per_session(store: SessionStore, stereo_frames: list[tuple[bytes, bytes]]) -> None:
    with client_for(store, max_fps=0.5) as c:  # a burst of 2 s = 1 frame, then one every 2 s
        sid = c.post("/sessions", json={"camera": CAMERA, "depth": "none"}).json()["id"]
        post_png(c, sid, 0, stereo_frames[0][0])
        r = c.post(f"/sessions/{sid}/frames", params={"frame_index": 1}, content=stereo_frames[1][0],
                   headers={"content-type": "image/png"})  # fmt: skip
        assert r.status_code == 429 and r.json()["error"] == "frame_rate_exceeded"
        assert int(r.headers["retry-after"]) >= 1
        other = c.post("/sessions", json={"camera": CAMERA, "depth": "none"}).json()["id"]
        post_png(c, other, 0, stereo_frames[0][0])  # the limit is per session
        assert c.get(f"/sessions/{sid}").json()["frame_count"] == 1  # the refused frame left no trace


def test_bench_measures_redis_bytes_per_frame_without_the_streams_fixed_cost(redis_store: RedisStore) -> None:
    from service.bench.load import marginal_stream_bytes

    store = redis_store
    for _ in range(3):  # a short stream: its fixed cost and allocation rounding dominate MEMORY USAGE
        store.r.xadd("dfvo:probe:traj", {"r": b"x" * 270})
    per_frame = marginal_stream_bytes(store.r, "dfvo:probe:traj")
    assert 270 < per_frame < 400  # the payload plus the entry's id and header
    assert (store.r.memory_usage("dfvo:probe:traj") or 0) / 3 > per_frame
    assert not store.r.exists("dfvo:probe:traj:probe")


def test_a_depth_camera_session_keeps_a_local_map_by_default(store: SessionStore) -> None:
    """RGB-D frames (a 16-bit depth PNG as part 'depth') over POST: the map is on unless the client turns it
    off ("auto" decided by the session's depth), the same poses as asking for it, keyframes and revisions
    in the answers; with it off, the front end's poses and no keyframe."""
    from dfvo_core.synthetic import RoomScene, handheld_trajectory
    from service.api.schemas import CameraIn
    from tests.conftest import CAMERA as ROOM_CAMERA

    scene = RoomScene(seed=2)
    frames = []
    for T in handheld_trajectory(12, "orbit", seed=2):
        image, depth = scene.render(ROOM_CAMERA, T)
        mm = np.round(np.nan_to_num(depth, nan=0.0) * 5000).clip(0, 65535).astype(np.uint16)
        frames.append((cv2.imencode(".png", image)[1].tobytes(), cv2.imencode(".png", mm)[1].tobytes()))
    camera = CameraIn.of(ROOM_CAMERA).model_dump()

    def track(c: TestClient, tracker: dict[str, Any]) -> list[dict]:
        body = {"camera": camera, "depth": "image", "depth_scale": 5000.0, "tracker": tracker}
        sid = c.post("/sessions", json=body).json()["id"]
        answers = []
        for k, (image, depth) in enumerate(frames):
            files = {"image": ("i.png", image, "image/png"), "depth": ("d.png", depth, "image/png")}
            r = c.post(f"/sessions/{sid}/frames", params={"frame_index": k, "timestamp": k / 30}, files=files)
            assert r.status_code == 200, r.text
            answers.append(r.json())
        return answers

    with client_for(store) as c:
        auto, on = track(c, {}), track(c, {"map": {"enabled": True}})
        off, said_auto = track(c, {"map": {"enabled": False}}), track(c, {"map": {"enabled": "auto"}})
    # the decision is kept with the session as created (a later version resumes it the same way)
    from service.api.manager import SessionManager
    from service.api.schemas import SessionCreate

    manager = SessionManager(store, Settings())
    sid = manager.create(SessionCreate.model_validate({"camera": camera, "depth": "image",
                                                      "tracker": {"map": {"window": 5}}}))  # fmt: skip
    assert manager.request_of(sid).tracker == {"map": {"window": 5, "enabled": True}}
    stereo = manager.create(SessionCreate.model_validate({"camera": camera, "depth": "stereo",
                                                         "stereo_baseline_m": 0.5}))  # fmt: skip
    assert manager.request_of(stereo).tracker == {"map": {"enabled": False}}
    manager.close()
    assert [a["pose"] for a in auto] == [a["pose"] for a in on] == [a["pose"] for a in said_auto]
    assert auto[0]["keyframe"] and sum(a["keyframe"] for a in auto) >= 2 and any(a["revisions"] for a in auto)
    assert not any(a["keyframe"] or a["revisions"] for a in off)
    assert any(a["pose"] != f["pose"] for a, f in zip(auto[1:], off[1:], strict=True))
    assert all(a["scale_source"] in ("depth", "pnp") and a["metric"] for a in auto[1:])


def test_kept_keyframe_images_are_written_once_beside_the_checkpoint(
    store: SessionStore, stereo_frames: list[tuple[bytes, bytes]]
) -> None:
    """With the local map, each kept keyframe's image is stored once, beside the checkpoint rather than in
    it (a 12-keyframe archive would otherwise cross with every frame); the store hands the checkpoint back
    whole; a reset and a delete drop them."""
    from dfvo_core import OdometryState
    from dfvo_core.revisit import KEPT_IMAGE_PREFIX
    from dfvo_core.state import decode_arrays
    from service.api.commit import kept_change
    from service.api.store.redis_store import RedisStore

    body = {"camera": CAMERA, "depth": "stereo", "stereo_baseline_m": DEMO_BASELINE_M,
            "tracker": {"map": {"enabled": True, "revisit": {"keyframes": 3}}}}  # fmt: skip
    with client_for(store) as c:
        sid = c.post("/sessions", json=body).json()["id"]
        answers = [post_stereo(c, sid, k, p) for k, p in enumerate(stereo_frames)]
        assert sum(a["keyframe"] for a in answers) > 3  # more keyframes than are kept: some were let go
        whole = store.state(sid)
        assert whole is not None
        state = OdometryState.from_bytes(whole)
        kept = state.kept_images()
        assert len(kept) == 3 and state.map.archive.frames_a.tolist() == [int(n[len(KEPT_IMAGE_PREFIX):]) for n in kept]
        if isinstance(store, RedisStore):
            checkpoint = store.r.get(key(sid, "state"))
            assert sorted(store.r.hkeys(key(sid, "kept"))) == sorted(n.encode() for n in kept)
            assert store.r.ttl(key(sid, "kept")) > 0  # expires with the session's other keys
        else:
            assert isinstance(store, MemoryStore)
            checkpoint = store._state[sid]
        assert checkpoint is not None and not any(n.startswith(KEPT_IMAGE_PREFIX) for n in decode_arrays(checkpoint)[1])
        assert len(whole) - len(checkpoint) > 3 * kept[next(iter(kept))].nbytes
        # what a commit sends: only the images kept or let go since the state it was tracked from
        assert kept_change(state, state) is None
        change = kept_change(OdometryState(), state)
        assert change is not None and sorted(change.add) == sorted(kept) and change.drop == ()
        assert c.post(f"/sessions/{sid}/reset").status_code == 200
        assert store.state(sid) is None
        post_stereo(c, sid, 0, stereo_frames[0])
        assert OdometryState.from_bytes(store.state(sid) or b"").kept_images().keys() <= {f"{KEPT_IMAGE_PREFIX}0"}
        assert c.delete(f"/sessions/{sid}").status_code == 204
        assert store.state(sid) is None
        if isinstance(store, RedisStore):
            assert not store.r.exists(key(sid, "kept"))
