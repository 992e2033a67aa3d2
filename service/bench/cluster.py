"""``dfvo bench cluster``: the same sessions on one Redis and on a three-primary Redis Cluster, then a
primary killed mid-stream.

Each topology gets its own private store and one ``dfvo serve`` process; ``sessions`` clients stream
``frames`` frames each at once (POST, one frame at a time, waiting as a 429/503 answer's ``Retry-After``
says). Reported per topology: frames per second, the bytes the service sent to Redis per frame (the
primaries' network input), the bytes the cluster's replicas were sent per frame (replication), the stored
bytes per frame (a trajectory entry) and per session (the checkpoint), the sessions' spread over the
primaries, and whether every trajectory equals the in-process one (``dfvo run``'s). The failover phase
kills the primary that holds most sessions after frame ``kill_after``: its replica takes over; reported
are the answers by status, how long frames were refused, and whether any acknowledged frame is missing
from the final trajectories (compared pose by pose).
"""

from __future__ import annotations

import shutil
import signal
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import redis

from service.api.store.redis_keys import key
from service.api.store.redis_store import RedisStore
from service.bench.gateway import in_process_positions, session_body
from service.bench.load import marginal_stream_bytes
from service.bench.local_redis import LocalRedis, LocalRedisCluster, free_port
from service.bench.service import start_service
from service.io.datasets import open_sequence

__all__ = ["Streamed", "bench_cluster", "stream_sessions"]


@dataclass
class Streamed:
    """What the clients saw: each session's acknowledged answers (frame index → position), the answers
    by status, refusals without Retry-After, and the longest stretch a session was refused."""

    positions: dict[str, dict[int, list[float]]] = field(default_factory=dict)
    statuses: Counter[int] = field(default_factory=Counter)
    refusals_without_retry_after: int = 0
    longest_refusal_s: float = 0.0
    wall_s: float = 0.0


def stream_sessions(url: str, body: dict[str, Any], parts: list[dict[str, Any]], sessions: int,
                    after_frame: tuple[int, Callable[[list[str]], None]] | None = None) -> Streamed:  # fmt: skip
    """``sessions`` clients at once, each creating a session and posting every frame of ``parts`` in turn;
    ``after_frame = (k, fn)``: ``fn(session ids)`` runs once every session has frame ``k`` acknowledged
    (the others wait), e.g. to kill a store node."""
    out, guard = Streamed(), threading.Lock()
    barrier = threading.Barrier(sessions, timeout=600) if after_frame else None  # broken when a session fails
    ids: list[str] = []

    def call(c: httpx.Client, method: str, path: str, **kw: Any) -> httpx.Response:
        refused_at = None
        deadline = time.perf_counter() + 300  # refused for longer than this: the run has failed
        while True:
            r = c.request(method, path, **kw)
            with guard:
                out.statuses[r.status_code] += 1
            if r.status_code not in (429, 503):
                if refused_at is not None:
                    with guard:
                        out.longest_refusal_s = max(out.longest_refusal_s, time.perf_counter() - refused_at)
                return r
            refused_at = refused_at or time.perf_counter()
            if time.perf_counter() > deadline:
                raise RuntimeError(f"{method} {path} refused for 300 s: {r.status_code} {r.text[:200]}")
            retry = r.headers.get("retry-after")
            if retry is None:
                with guard:
                    out.refusals_without_retry_after += 1
            time.sleep(min(float(retry or 1), 2.0))

    def session(_: int) -> None:
        try:
            stream_one()
        except BaseException:
            if barrier is not None:
                barrier.abort()  # the others stop waiting for this one
            raise

    def stream_one() -> None:
        with httpx.Client(base_url=url, timeout=300) as c:
            sid = call(c, "POST", "/sessions", json=body).json()["id"]
            with guard:
                ids.append(sid)
                out.positions[sid] = {}
            for k, files in enumerate(parts):
                r = call(c, "POST", f"/sessions/{sid}/frames", params={"frame_index": k}, files=files)
                r.raise_for_status()
                out.positions[sid][k] = r.json()["pose"]["translation"]
                if barrier is not None and after_frame is not None and k == after_frame[0]:
                    if barrier.wait() == 0:
                        after_frame[1](list(ids))
                    barrier.wait()

    start = time.perf_counter()
    with ThreadPoolExecutor(max_workers=sessions) as pool:
        list(pool.map(session, range(sessions)))
    out.wall_s = time.perf_counter() - start
    return out


def _frames(source: str, frames: int) -> tuple[dict[str, Any], list[dict[str, Any]], np.ndarray]:
    seq = open_sequence(source)
    stereo, body = session_body(seq)
    parts = [{"image": ("l.png", s.image.read_bytes(), "image/png"),  # type: ignore[union-attr]
              **({"right": ("r.png", s.right_image.read_bytes(), "image/png")} if stereo else {})}  # type: ignore[union-attr]
             for s in seq.specs[:frames]]  # fmt: skip
    return body, parts, in_process_positions(seq, frames)


@contextmanager
def _served(redis_url: str | None, settings: dict[str, str]) -> Iterator[tuple[str, Any]]:
    port = free_port()
    proc = start_service(port, redis_url, {"DFVO_WORKERS": "0", **settings})
    try:
        yield f"http://127.0.0.1:{port}", proc
    finally:
        proc.terminate()
        proc.wait(30)


def _net(ports: list[int]) -> dict[int, tuple[int, int]]:
    """Per server: (network bytes in, bytes sent to its replicas) so far."""
    out = {}
    for port in ports:
        with redis.Redis(port=port) as client:
            stats = client.info("stats")
        out[port] = (int(stats["total_net_input_bytes"]), int(stats.get("total_net_repl_output_bytes", 0)))
    return out


def _sent(
    before: dict[int, tuple[int, int]], after: dict[int, tuple[int, int]], primaries: list[int]
) -> tuple[int, int]:
    """(bytes the service sent the primaries, bytes the primaries sent their replicas) between two looks."""
    return (sum(after[p][0] - before[p][0] for p in primaries), sum(after[p][1] - before[p][1] for p in primaries))


def _primaries(cluster: LocalRedisCluster) -> list[int]:
    out = []
    for node in (n for n in cluster.nodes if n.proc is not None):
        with redis.Redis(port=node.port) as client:
            if client.info("replication")["role"] == "master":
                out.append(node.port)
    return out


def _figures(name: str, s: Streamed, expected: np.ndarray, frames: int, net: tuple[int, int],
             client: Any) -> dict[str, Any]:  # fmt: skip
    n = sum(len(p) for p in s.positions.values())
    diff = max(float(np.abs(np.array([p[k] for k in sorted(p)]) - expected).max()) for p in s.positions.values())
    traj = [marginal_stream_bytes(client, key(sid, "traj")) for sid in s.positions]
    state = [client.memory_usage(key(sid, "state"), samples=0) or 0 for sid in s.positions]
    return {
        "store": name, "sessions": len(s.positions), "frames_answered": n,
        "frames_per_s": n / s.wall_s, "answers_by_status": dict(sorted(s.statuses.items())),
        "redis_net_in_bytes_per_frame": net[0] / n, "redis_replication_bytes_per_frame": net[1] / n,
        "stored_traj_bytes_per_frame": float(np.mean(traj)),
        "stored_state_bytes_per_session": float(np.mean(state)),
        "max_position_diff_vs_in_process_m": diff,
    }  # fmt: skip


def bench_cluster(source: str, sessions: int = 8, frames: int = 50, kill_after: int | None = 25) -> dict[str, Any]:
    binary = shutil.which("redis-server")
    if binary is None:
        raise RuntimeError("needs redis-server (apt-get install redis-server)")
    body, parts, expected = _frames(source, frames)
    report: dict[str, Any] = {"source": source, "sessions": sessions, "frames_per_session": frames}
    with tempfile.TemporaryDirectory() as folder:
        single = LocalRedis(binary, Path(folder) / "single", ("--appendonly", "yes", "--appendfsync", "everysec"))
        (Path(folder) / "single").mkdir()
        single.start()
        try:
            with _served(single.url, {}) as (url, _):
                before = _net([single.port])
                s = stream_sessions(url, body, parts, sessions)
                net = _sent(before, _net([single.port]), [single.port])
                report["single"] = _figures("single", s, expected, frames, net, redis.Redis(port=single.port))
        finally:
            single.stop()
        cluster = LocalRedisCluster(binary, Path(folder) / "cluster")
        cluster.start()
        try:
            rc = redis.RedisCluster(host="127.0.0.1", port=cluster.nodes[0].port)
            for wait in (0, 1):  # acknowledged once on the primary, and once on its replica too
                settings = {"DFVO_REDIS_CLUSTER_NODES": cluster.startup_nodes, "DFVO_REDIS_WAIT_REPLICAS": str(wait)}
                with _served(None, settings) as (url, _):
                    primaries = _primaries(cluster)
                    before = _net(primaries)
                    s = stream_sessions(url, body, parts, sessions)
                    net = _sent(before, _net(primaries), primaries)
                    name = f"cluster_wait{wait}"
                    report[name] = _figures(f"cluster (3 primaries, 1 replica each, WAIT {wait})", s, expected,
                                            frames, net, rc)  # fmt: skip
                    spread = Counter(cluster.node_serving(key(sid, "meta")).port for sid in s.positions)
                    report[name]["sessions_per_primary"] = sorted(spread.values(), reverse=True)
                    if wait and kill_after is not None:
                        report["failover"] = _failover(url, body, parts, sessions, kill_after, expected, cluster)
        finally:
            cluster.stop()
    for wait in (0, 1):
        report[f"cluster_wait{wait}_over_single_fps"] = (
            report[f"cluster_wait{wait}"]["frames_per_s"] / report["single"]["frames_per_s"]
        )
    return report


def _failover(url: str, body: dict[str, Any], parts: list[dict[str, Any]], sessions: int, kill_after: int,
              expected: np.ndarray, cluster: LocalRedisCluster) -> dict[str, Any]:  # fmt: skip
    """New sessions streamed while the primary holding most of them is killed (SIGKILL) after frame
    ``kill_after``; once its replica has taken over, the killed node is started again (as a restart
    policy would), and rejoins as the new primary's replica. Every acknowledged answer is then looked up
    in the store, pose by pose. With ``DFVO_REDIS_WAIT_REPLICAS=1`` the new primary's sessions are refused
    (503) from the kill until their primary has a replica again: nothing is acknowledged that a second
    failure could lose."""
    killed: dict[str, Any] = {}
    restarter: list[threading.Thread] = []

    def restart(node: LocalRedis, probe: str, t0: float) -> None:
        deadline = time.perf_counter() + 60
        while cluster.node_serving(probe).port == node.port and time.perf_counter() < deadline:
            time.sleep(0.1)
        if cluster.node_serving(probe).port != node.port:
            killed["replica_took_over_s"] = time.perf_counter() - t0
        node.start()
        killed["killed_node_back_s"] = time.perf_counter() - t0

    def kill(ids: list[str]) -> None:
        owners = Counter(cluster.node_serving(key(sid, "meta")).port for sid in ids)
        port, count = owners.most_common(1)[0]
        probe = key(next(sid for sid in ids if cluster.node_serving(key(sid, "meta")).port == port), "meta")
        node = next(n for n in cluster.nodes if n.port == port)
        assert node.proc is not None
        node.proc.send_signal(signal.SIGKILL)
        node.proc.wait(10)
        node.proc = None
        killed.update(port=port, sessions_on_it=count)
        restarter.append(threading.Thread(target=restart, args=(node, probe, time.perf_counter()), daemon=True))
        restarter[0].start()

    s = stream_sessions(url, body, parts, sessions, after_frame=(kill_after, kill))
    for t in restarter:
        t.join(60)
    store = RedisStore(cluster_nodes=cluster.startup_nodes_alive)
    lost, diff = 0, 0.0
    try:
        for sid, acked in s.positions.items():
            stored = {r.frame_index: [r.pose_3x4[3], r.pose_3x4[7], r.pose_3x4[11]] for r in store.trajectory(sid)}
            lost += sum(1 for k in acked if k not in stored or np.abs(np.subtract(stored[k], acked[k])).max() > 1e-9)
            diff = max(diff, float(np.abs(np.array([acked[k] for k in sorted(acked)]) - expected).max()))
    finally:
        store.close()
    return {
        "killed_primary_after_frame": kill_after, "sessions_on_killed_primary": killed.get("sessions_on_it"),
        "replica_took_over_s": killed.get("replica_took_over_s"),
        "killed_node_back_s": killed.get("killed_node_back_s"),
        "answers_by_status": dict(sorted(s.statuses.items())),
        "refusals_without_retry_after": s.refusals_without_retry_after,
        "longest_refusal_s": s.longest_refusal_s,
        "acknowledged_frames": sum(len(p) for p in s.positions.values()), "acknowledged_frames_lost": lost,
        "max_position_diff_vs_in_process_m": diff,
    }  # fmt: skip
