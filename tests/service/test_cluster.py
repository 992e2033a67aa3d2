"""The store on a Redis Cluster: three primaries with a replica each, ``redis-server`` processes on loopback
ports (``service.bench.local_redis.LocalRedisCluster``), in front of a real ``dfvo serve`` process.

Sessions spread over the cluster's slots give the in-process trajectory (what ``dfvo run`` computes); a
primary killed mid-stream is replaced by its replica, and with ``DFVO_REDIS_WAIT_REPLICAS=1`` no frame that
was acknowledged is missing afterwards. And the keys of the layout before hash tags are moved on a single
server."""

from __future__ import annotations

import json
import shutil
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from service.api.settings import Settings
from service.api.store.redis_keys import key, parse_nodes
from service.api.store.redis_store import RedisStore
from service.bench.cluster import _failover, _frames, _served, stream_sessions
from service.bench.local_redis import LocalRedisCluster
from service.demo import render_demo_sequence

pytestmark = pytest.mark.redis
needs_cli = pytest.mark.skipif(shutil.which("redis-cli") is None,
                               reason="no redis-cli (Debian's redis-tools) to join a cluster")
FRAMES = 10


@pytest.fixture
def cluster(tmp_path: Path, redis_binary: str) -> Iterator[LocalRedisCluster]:
    c = LocalRedisCluster(redis_binary, tmp_path / "cluster")
    c.start()
    try:
        yield c
    finally:
        c.stop()


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, list[dict], np.ndarray]:
    """The demo drive (stereo) as a client posts it, and the in-process positions."""
    return _frames(str(render_demo_sequence(tmp_path_factory.mktemp("drive") / "seq", frames=FRAMES)), FRAMES)


@needs_cli
def test_sessions_spread_over_the_cluster_give_the_in_process_trajectories(
    cluster: LocalRedisCluster, drive: tuple[dict, list[dict], np.ndarray]
) -> None:
    body, parts, expected = drive
    with _served(None, {"DFVO_REDIS_CLUSTER_NODES": cluster.startup_nodes}) as (url, _):
        streamed = stream_sessions(url, body, parts, sessions=8)
    assert streamed.statuses == Counter({200: 8 * FRAMES, 201: 8})
    for positions in streamed.positions.values():
        assert np.abs(np.array([positions[k] for k in range(FRAMES)]) - expected).max() <= 1e-6
    # the sessions live on more than one primary, and each session's keys on one
    owners = Counter(cluster.node_serving(key(sid, "meta")).port for sid in streamed.positions)
    assert len(owners) >= 2, owners
    store = RedisStore(cluster_nodes=cluster.startup_nodes)
    try:
        assert sorted(store.ids()) == sorted(streamed.positions)
        for sid in streamed.positions:
            assert {cluster.node_serving(key(sid, p)).port for p in ("meta", "state", "traj", "lock")} == {
                cluster.node_serving(key(sid, "meta")).port
            }
            assert [r.frame_index for r in store.trajectory(sid)] == list(range(FRAMES))
        sid = next(iter(streamed.positions))
        store.reset(sid)
        assert store.last(sid) is None and store.meta(sid) is not None
        assert store.delete(sid) and sid not in store.ids()
    finally:
        store.close()


@needs_cli
def test_a_primary_killed_mid_stream_loses_no_acknowledged_frame(
    cluster: LocalRedisCluster, drive: tuple[dict, list[dict], np.ndarray]
) -> None:
    """SIGKILL of the primary holding most sessions after frame 4: frames are refused (503, Retry-After)
    until its replica has taken over, then the streams go on; every acknowledged pose is in the store."""
    _, _, expected = drive
    settings = {"DFVO_REDIS_CLUSTER_NODES": cluster.startup_nodes, "DFVO_REDIS_WAIT_REPLICAS": "1"}
    with _served(None, settings) as (url, _):
        r = _failover(url, drive[0], drive[1], 4, 4, expected, cluster)
    assert r["acknowledged_frames"] == 4 * FRAMES and r["acknowledged_frames_lost"] == 0, r
    assert r["max_position_diff_vs_in_process_m"] <= 1e-6, r
    assert r["refusals_without_retry_after"] == 0 and set(r["answers_by_status"]) <= {200, 201, 503}, r
    assert r["sessions_on_killed_primary"] >= 1


def test_a_commit_short_of_its_replicas_is_refused_and_not_answered_as_replicated(
    redis_url: str, drive: tuple[dict, list[dict], np.ndarray]
) -> None:
    """A lone server has no replica: with ``wait_replicas=1`` a session's creation and a frame are stored
    but not acknowledged (503), and a frame sent again is refused the same way, never answered as if it
    were replicated."""
    from fastapi.testclient import TestClient

    from service.api.app import create_app

    store = RedisStore(redis_url, wait_replicas=1, wait_timeout_ms=20)
    body, parts, _ = drive
    with TestClient(create_app(Settings(workers=0), RedisStore(redis_url))) as plain:
        sid = plain.post("/sessions", json=body).json()["id"]  # created where nothing waits for replicas
    with TestClient(create_app(Settings(workers=0), store)) as c:
        r = c.post("/sessions", json=body)
        assert r.status_code == 503 and "0 of 1 replicas" in r.json()["detail"], r.text
        files = parts[0]
        for _ in range(2):
            r = c.post(f"/sessions/{sid}/frames", params={"frame_index": 0}, files=files)
            assert r.status_code == 503 and r.headers["retry-after"], r.text
            assert r.json()["error"] == "store_unavailable" and "0 of 1 replicas" in r.json()["detail"]
        assert [rec.frame_index for rec in store.trajectory(sid)] == [0]  # stored on the primary all along


def test_sessions_of_the_layout_before_hash_tags_are_moved(redis_url: str) -> None:
    store = RedisStore(redis_url)
    sid = "legacy0123456789abcdef0123456789"
    store.create(sid, {"hello": 1}, ttl_s=600)
    store.set_ground_truth(sid, b"0 0 0", ttl_s=600)
    store.r.xadd(key(sid, "traj"), {"r": b"x"})
    for part in ("meta", "gt", "traj"):  # what a deployment before hash tags wrote
        store.r.rename(key(sid, part), f"dfvo:{sid}:{part}")
    store.r.zrem("dfvo:index", sid)
    store.r.sadd("dfvo:sessions", sid)
    assert store.meta(sid) is None and sid not in store.ids()
    assert store.migrate() == 1
    assert store.meta(sid) == {"hello": 1} and store.ground_truth(sid) == b"0 0 0" and sid in store.ids()
    assert not store.r.exists("dfvo:sessions")
    assert store.r.xlen(key(sid, "traj")) == 1 and 0 < store.r.ttl(key(sid, "meta")) <= 600
    assert not store.r.exists(f"dfvo:{sid}:meta", f"dfvo:{sid}:gt", f"dfvo:{sid}:traj")
    assert store.migrate() == 0
    store.delete(sid)


def test_cluster_nodes_are_read_from_the_settings_or_refused() -> None:
    nodes = parse_nodes(" 10.0.0.1:7000, redis-b:7001 ,")
    assert [(n.host, n.port) for n in nodes] == [("10.0.0.1", 7000), ("redis-b", 7001)]
    for bad in ("", "10.0.0.1", "host:port", ":7000"):
        with pytest.raises(ValueError, match=r"cluster node|no cluster nodes"):
            parse_nodes(bad)
    settings = Settings.model_validate(json.loads('{"redis_cluster_nodes": "a:1", "redis_wait_replicas": 1}'))
    assert settings.redis_cluster_nodes == "a:1" and settings.redis_wait_replicas == 1


def test_a_cluster_that_is_not_there_is_503_not_a_service_that_does_not_start() -> None:
    from fastapi.testclient import TestClient

    from service.api.app import create_app

    store = RedisStore(cluster_nodes="127.0.0.1:1")  # nothing listens on port 1
    assert store.cluster and not store.ping()
    with TestClient(create_app(Settings(workers=0), store)) as c:
        r = c.post("/sessions", json={"camera": {"fx": 100, "fy": 100, "cx": 32, "cy": 24, "width": 64, "height": 48}})
        assert r.status_code == 503 and r.json()["error"] == "store_unavailable" and r.headers["retry-after"]
        assert c.get("/readyz").status_code == 503


@pytest.mark.parametrize("kind", ["memory", pytest.param("redis", marks=pytest.mark.redis)])
def test_a_view_is_kept_only_if_newest_for_a_live_session_not_reset_since(
    kind: str, request: pytest.FixtureRequest
) -> None:
    """Views are written after their frame's lock is released: one of an older frame (two replicas finishing
    out of order), of before a reset, or of a deleted session must not land."""
    from service.api.store import MemoryStore

    store = MemoryStore() if kind == "memory" else RedisStore(request.getfixturevalue("redis_url"))
    sid = "view0123456789abcdef0123456789ab"
    store.create(sid, {"a": 1}, ttl_s=600)
    assert store.set_view(sid, b"five", 5, "0", 60) and store.view(sid) == b"five"
    assert not store.set_view(sid, b"four", 4, "0", 60) and store.view(sid) == b"five"  # older: refused
    store.reset(sid)
    assert store.view(sid) is None
    assert not store.set_view(sid, b"six", 6, "0", 60)  # tracked before the reset
    assert store.set_view(sid, b"zero", 0, "1", 60) and store.view(sid) == b"zero"
    assert store.delete(sid)
    assert not store.set_view(sid, b"one", 1, "1", 60) and store.view(sid) is None
    if isinstance(store, RedisStore):
        assert not store.r.exists(key(sid, "view"))  # nothing left behind for the expiry to find


def test_an_error_reply_to_a_sent_commit_is_store_unavailable_and_the_connection_goes_back(redis_url: str) -> None:
    """CLUSTERDOWN, TRYAGAIN, READONLY, OOM to the commit script (or to its WAIT): 503, never a raw error (a
    500); every reply is read first, so the pooled connection stays in step."""
    import redis

    from service.api.store.base import StoreUnavailableError
    from service.api.store.redis_frame import RedisFrame, _PendingCommit

    class Conn:
        def __init__(self, replies: list[object]) -> None:
            self.replies = replies

        def read_response(self) -> object:
            reply = self.replies.pop(0)
            if isinstance(reply, Exception):
                raise reply
            return reply

        def disconnect(self) -> None: ...

    class Pool:
        def __init__(self) -> None:
            self.released: list[Conn] = []

        def release(self, conn: Conn) -> None:
            self.released.append(conn)

    txn = RedisFrame(RedisStore(redis_url), "sid", "token", {}, None, 60_000)
    errors = [redis.exceptions.ClusterDownError("CLUSTERDOWN"), redis.exceptions.TryAgainError("TRYAGAIN"),
              redis.exceptions.ReadOnlyError("READONLY"), redis.exceptions.OutOfMemoryError("OOM")]  # fmt: skip
    for replies in ([e, 0] for e in errors):
        conn, pool = Conn(replies), Pool()
        with pytest.raises(StoreUnavailableError, match="refused the commit"):
            _PendingCommit(txn, conn, pool, (None, b"rest", 60, None), 2).wait()
        assert conn.replies == [] and pool.released == [conn]
    conn = Conn([1, redis.exceptions.ResponseError("ERR WAIT cannot be used with replica instances")])
    with pytest.raises(StoreUnavailableError):
        _PendingCommit(txn, conn, Pool(), (None, b"rest", 60, None), 2).wait()
