"""Where the Redis store keeps a session, how it connects (one server or a cluster), and the migration
of keys written before the cluster layout.

Every key of a session carries the session id as its hash tag, ``dfvo:{<id>}:<part>``, so that a
session's keys share one cluster slot: the fenced commit (one script over the lock, the checkpoint, the
trajectory and the metadata) then runs on one node, on a cluster as on a single server. The index of
sessions (``dfvo:index``, a sorted set scored by creation time) lives in a slot of its own and is never
written in the same step as a session's keys: it is written first, so it may name a session whose keys
are not there (yet, or any more: the store prunes such an entry once it is older than a creation takes),
never the other way round.

Deployments before this layout wrote ``dfvo:<id>:<part>``; :func:`migrate_legacy_keys` renames them
and their index (a set, ``dfvo:sessions``), on a single server only: those deployments could not run on
a cluster."""

from __future__ import annotations

import logging
import time
from typing import Any

import redis
from redis.cluster import ClusterNode, RedisCluster

__all__ = ["DOWN", "INDEX", "connect", "key", "migrate_legacy_keys", "parse_nodes"]

log = logging.getLogger("dfvo.service")

INDEX = "dfvo:index"
_LEGACY_INDEX = "dfvo:sessions"
# the parts a session keeps beyond its transient lock and staged checkpoints
_PARTS = ("meta", "state", "traj", "gt", "gen")
# what means "the store cannot answer now" (the service answers 503 with Retry-After): a server that is
# down, timing out or out of memory, and a cluster failing over (a slot without a primary, CLUSTERDOWN,
# TRYAGAIN, a write to a demoted primary)
DOWN: tuple[type[Exception], ...] = (
    redis.exceptions.ConnectionError, redis.exceptions.TimeoutError, redis.exceptions.ClusterError,
    redis.exceptions.TryAgainError, redis.exceptions.SlotNotCoveredError,
    redis.exceptions.RedisClusterUnreachableError,
    redis.exceptions.ReadOnlyError,  # a primary demoted to a replica under us
    redis.exceptions.OutOfMemoryError,
)  # fmt: skip

Client = redis.Redis | RedisCluster


def key(session_id: str, part: str) -> str:
    """A session's key: its id as the hash tag (one cluster slot per session)."""
    return f"dfvo:{{{session_id}}}:{part}"


def parse_nodes(nodes: str) -> list[ClusterNode]:
    """``host:port,host:port``: a cluster's startup nodes (any few of them; the rest are discovered)."""
    out = []
    for item in (n.strip() for n in nodes.split(",")):
        if not item:
            continue
        host, sep, port = item.rpartition(":")
        if not sep or not host or not port.isdigit():
            raise ValueError(f"cluster node {item!r} is not host:port")
        out.append(ClusterNode(host, int(port)))  # type: ignore[no-untyped-call]
    if not out:
        raise ValueError("no cluster nodes given")
    return out


def connect(url: str | None, cluster_nodes: str | None) -> Client:
    """A client of one server (``url``) or of a cluster (``cluster_nodes``, or a ``url`` of any of its nodes
    with ``cluster=true`` in its query); the connection opens on first use, so a store that is down at
    start-up is a 503 on the first request, not a process that does not start."""
    common: dict[str, Any] = {"socket_timeout": 5.0, "socket_connect_timeout": 2.0}
    if cluster_nodes:
        # full coverage not required: while one primary fails over, the sessions of the others go on
        return RedisCluster(startup_nodes=parse_nodes(cluster_nodes), require_full_coverage=False, **common)
    if url is None:
        raise ValueError("a Redis URL or cluster nodes are needed")
    base, _, query = url.partition("?")
    params = [p for p in query.split("&") if p]
    if "cluster=true" in params:
        rest = "&".join(p for p in params if p != "cluster=true")
        return RedisCluster.from_url(base + (f"?{rest}" if rest else ""), require_full_coverage=False, **common)
    return redis.Redis.from_url(url, retry_on_timeout=True, **common)


def migrate_legacy_keys(client: Client) -> int:
    """Rename the keys of sessions written as ``dfvo:<id>:<part>`` to ``dfvo:{<id>}:<part>`` (each part
    only where the new key does not exist yet, keeping its expiry); the number of sessions moved. Locks
    and staged checkpoints are not moved: they belong to frames of replicas still running the old code,
    which must be stopped before new replicas start."""
    if isinstance(client, RedisCluster):
        return 0  # the old layout could not commit on a cluster: nothing there to move
    moved = 0
    for raw in client.scan_iter(match="dfvo:*:meta", count=500):
        name = raw.decode()
        session_id = name[len("dfvo:") : -len(":meta")]
        if session_id.startswith("{") or ":" in session_id:
            continue
        if client.eval(_MIGRATE, 2 * len(_PARTS), *(f"dfvo:{session_id}:{p}" for p in _PARTS),
                       *(key(session_id, p) for p in _PARTS)):  # fmt: skip
            moved += 1
    if client.type(_LEGACY_INDEX) == b"set":
        members = client.smembers(_LEGACY_INDEX)
        if members:
            client.zadd(INDEX, {(m.decode() if isinstance(m, bytes) else m): time.time() for m in members}, nx=True)
        client.delete(_LEGACY_INDEX)
    if moved:
        log.info("store: moved %d sessions to the cluster key layout", moved)
    return moved


# KEYS: the legacy parts, then the new ones (as many); renames each legacy key whose new one is free
_MIGRATE = """
local n = #KEYS / 2
local moved = 0
for i = 1, n do
  if redis.call('exists', KEYS[i]) == 1 and redis.call('exists', KEYS[n + i]) == 0 then
    redis.call('rename', KEYS[i], KEYS[n + i])
    moved = 1
  end
end
return moved
"""
