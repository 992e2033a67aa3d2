"""Redis store: what must survive a process, shared by replicas; one server or a Redis Cluster.

Keys per session ``s`` (all expire together after the idle TTL; ``{s}`` is the hash tag, so that a
session's keys share one cluster slot, see :mod:`service.api.store.redis_keys`):
``dfvo:{s}:meta`` (JSON), ``dfvo:{s}:state`` (tracker checkpoint bytes), ``dfvo:{s}:traj`` (a Redis
Stream, one entry per frame, field ``r`` = the compact pose record), ``dfvo:{s}:lock`` (per-session lock
for replicas taking turns, holding its holder's random token), ``dfvo:{s}:gt`` and ``dfvo:{s}:gen`` (the
viewer's ground truth and reset generation), ``dfvo:{s}:kept`` (the local map's kept images, a hash).

A frame costs three round trips: taking the lock reads the newest record in the same pipeline; while
the frame is tracked, the bulk of its checkpoint (~0.6 MB of arrays) is staged under the holder's own
key; then one script appends the rest of the checkpoint, moves it into place, adds the pose and
releases the lock atomically, only while the lock still holds the caller's token (a replica whose
lock expired cannot overwrite its successor's frames). Only the last carries the answer's latency.

With ``wait_replicas`` (a cluster's or a replicated server's), the commit is followed on the same
connection by ``WAIT``: a frame is acknowledged only once that many replicas have it, so that a primary
that dies and is replaced by its replica loses no acknowledged frame.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from typing import Any

import redis

from service.api.store.base import PoseRecord, RecordPage, SessionMissingError, StoreUnavailableError
from service.api.store.redis_frame import RedisFrame, script_sha, staged_key
from service.api.store.redis_keys import DOWN, INDEX, connect, key

__all__ = ["RedisStore"]

_k = key


# KEYS: lock, staged state; ARGV: token
_RELEASE = """
redis.call('del', KEYS[2])
if redis.call('get', KEYS[1]) == ARGV[1] then return redis.call('del', KEYS[1]) end
return 0
"""
# KEYS: meta, state, traj; ARGV: meta, ttl (s)
_CREATE = """
redis.call('set', KEYS[1], ARGV[1], 'EX', ARGV[2])
redis.call('del', KEYS[2], KEYS[3])
return 1
"""
# KEYS: state, traj, gen, meta, view, kept: drops the trajectory, the checkpoint (its kept segments too) and
# the newest view, counts the reset (the counter expires with the metadata, whose expiry each commit renews)
_RESET = """
redis.call('del', KEYS[1], KEYS[2], KEYS[5], KEYS[6])
redis.call('incr', KEYS[3])
local ttl = redis.call('pttl', KEYS[4])
if ttl > 0 then redis.call('pexpire', KEYS[3], ttl) end
return 1
"""
# KEYS: meta, view, gen; ARGV: the view, ttl (s), its frame index, the reset generation it was tracked in.
# Written after its frame's lock is released, so only while the session exists, has not been reset since,
# and has no newer view (frames of one session may be finished by two replicas out of order)
_SET_VIEW = """
if redis.call('exists', KEYS[1]) == 0 then return 0 end
if (redis.call('get', KEYS[3]) or '0') ~= ARGV[4] then return 0 end
local newest = redis.call('hget', KEYS[2], 'f')
if newest and tonumber(newest) >= tonumber(ARGV[3]) then return 0 end
redis.call('hset', KEYS[2], 'f', ARGV[3], 'd', ARGV[1])
redis.call('expire', KEYS[2], ARGV[2])
return 1
"""
_CREATING_S = 60.0  # an index entry without metadata younger than this may be a session being created
_RETRY_S = 0.02  # polling interval while another holder has the lock
_SWEEP_S = 0.25  # how often locks left behind by a store outage are retried
_DOWN = DOWN
_DOWN_OR_LOADING: tuple[type[Exception], ...] = (*DOWN, redis.exceptions.ResponseError)


class RedisStore:
    backend = "redis"

    def __init__(self, url: str | None = None, *, cluster_nodes: str | None = None, wait_replicas: int = 0,
                 wait_timeout_ms: int = 1000) -> None:  # fmt: skip
        self._address = (url, cluster_nodes)
        self._client: Any = None  # made on first use: a cluster client reads the slots when it is made
        self._client_guard = threading.Lock()
        self.cluster = bool(cluster_nodes) or "cluster=true" in (url or "").partition("?")[2].split("&")
        self.url = f"cluster {cluster_nodes}" if cluster_nodes else str(url)
        self.wait_replicas, self.wait_timeout_ms = wait_replicas, wait_timeout_ms
        # locks this process holds but could not release (the store was down): released as soon as it
        # answers again, by a thread of their own, so that a restarted Redis (its AOF keeps the lock
        # with its 60 s expiry) does not keep the session busy until then; the token fences as before
        self._unreleased: dict[tuple[str, str], str] = {}
        self._unreleased_guard = threading.Lock()
        self._sweeper: threading.Thread | None = None
        self._closing = threading.Event()

    @property
    def r(self) -> Any:
        """The client (``redis.Redis`` or ``RedisCluster``); a cluster none of whose nodes answers is
        :class:`StoreUnavailableError` here, as any other call to a store that is down."""
        if self._client is None:
            with self._client_guard:
                if self._client is None:
                    try:
                        self._client = connect(*self._address)
                    except (redis.exceptions.RedisError, redis.exceptions.RedisClusterException) as exc:
                        raise StoreUnavailableError(f"Redis at {self.url} is unreachable: {exc}") from exc
        return self._client

    def _script(self, text: str, keys: list[str], args: list[Any] | tuple[Any, ...] = ()) -> Any:
        """Run a script by its digest, loading it where the server does not have it (on a cluster: the node
        of the keys' slot)."""
        try:
            return self.r.evalsha(script_sha(text), len(keys), *keys, *args)
        except redis.exceptions.NoScriptError:
            return self.r.eval(text, len(keys), *keys, *args)

    def waits(self) -> list[tuple[Any, ...]]:
        """The WAIT that follows a write where frames wait for replicas (none otherwise)."""
        return [("WAIT", self.wait_replicas, self.wait_timeout_ms)] if self.wait_replicas else []

    def on_node(self, session_id: str, commands: list[tuple[Any, ...]],
                script: str | None = None) -> tuple[list[Any], int | None]:  # fmt: skip
        """``commands`` pipelined on one connection to the session's node, then :meth:`waits` (WAIT counts
        the writes before it on its own connection): (their replies, the replicas WAIT counted, or None).
        NOSCRIPT loads ``script`` and MOVED/ASK (nothing ran) refreshes the topology; both send again, twice
        at most. A node that went away is :class:`StoreUnavailableError` (the topology refreshed for the next
        call)."""
        sent = [*commands, *self.waits()]
        for _ in range(3):
            pipe = self._call(self.node, session_id).pipeline(transaction=False)
            for command in sent:
                pipe.execute_command(*command)
            try:
                replies = self._call(pipe.execute)
            except redis.exceptions.NoScriptError:  # a restarted Redis (or a promoted replica) forgot it
                if script is None:
                    raise
                self._call(lambda: self.node(session_id).script_load(script))
                continue
            except redis.exceptions.AskError:
                self.refresh_topology()
                continue
            except StoreUnavailableError:
                self.refresh_topology()
                raise
            return (replies[:-1], int(replies[-1])) if self.wait_replicas else (replies, None)
        raise StoreUnavailableError(f"the session's node at {self.url} kept refusing (its slot moving); try again")

    def check_replicated(self, acked: int | None, what: str) -> None:
        """:class:`StoreUnavailableError` when WAIT counted fewer replicas than frames wait for."""
        if acked is not None and acked < self.wait_replicas:
            raise StoreUnavailableError(
                f"{what} was stored but reached {acked} of {self.wait_replicas} replicas within "
                f"{self.wait_timeout_ms} ms, so it was not acknowledged; send it again (it is answered from the "
                "store once the replicas have it)"
            )

    def _durable_script(self, session_id: str, text: str, keys: list[str], args: list[Any]) -> Any:
        """A script followed, where frames wait for replicas, by WAIT on the same connection (creating and
        resetting a session: what a failover must not undo once answered)."""
        if not self.wait_replicas:
            return self._call(self._script, text, keys, args)
        (result,), acked = self.on_node(session_id, [("EVALSHA", script_sha(text), len(keys), *keys, *args)], text)
        self.check_replicated(acked, "the session's change")
        return result

    def _call(self, fn: Any, *args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except redis.exceptions.TimeoutError as exc:
            raise StoreUnavailableError(f"Redis at {self.url} timed out: {exc}") from exc
        except _DOWN as exc:
            raise StoreUnavailableError(f"Redis at {self.url} is unreachable: {exc}") from exc

    def node(self, session_id: str) -> redis.Redis:
        """A client of the server that holds the session's keys (the cluster's primary for its slot)."""
        if not self.cluster:
            return self.r  # type: ignore[no-any-return]
        return self.r.get_redis_connection(self.r.get_node_from_key(_k(session_id, "meta")))  # type: ignore[no-any-return]

    def refresh_topology(self) -> None:
        """After a node failed under a call made to it directly: learn the cluster's slots again (a
        primary may have been replaced by its replica); nothing on a single server."""
        if self.cluster:
            with contextlib.suppress(redis.exceptions.RedisError, redis.exceptions.RedisClusterException):
                self.r.nodes_manager.initialize()

    def migrate(self) -> int:
        """Move sessions written in the layout before hash tags (see :mod:`.redis_keys`)."""
        from service.api.store.redis_keys import migrate_legacy_keys

        return int(self._call(migrate_legacy_keys, self.r))

    def create(self, session_id: str, meta: dict[str, Any], ttl_s: int) -> None:
        # the index first (another slot on a cluster): it may name a session that never came to be
        self._call(self.r.zadd, INDEX, {session_id: time.time()})
        keys = [_k(session_id, p) for p in ("meta", "state", "traj")]
        self._durable_script(session_id, _CREATE, keys, [json.dumps(meta), ttl_s])

    def meta(self, session_id: str) -> dict[str, Any] | None:
        raw = self._call(self.r.get, _k(session_id, "meta"))
        return None if raw is None else dict(json.loads(raw))

    def count(self) -> int:
        return len(self.ids())

    def ids(self) -> list[str]:
        """The index less the sessions whose keys expired (pruned from it on the way)."""
        entries = self._call(self.r.zrange, INDEX, 0, -1, withscores=True)
        pipe = self.r.pipeline(transaction=False)
        for sid, _ in entries:
            pipe.exists(_k(sid.decode(), "meta"))
        exists = self._call(pipe.execute) if entries else []
        alive = [sid.decode() for (sid, _), e in zip(entries, exists, strict=True) if e]
        # a session without metadata is pruned from the index once it is older than a creation takes (it
        # may be one being created this instant: the index is written first)
        young = time.time() - _CREATING_S
        stale = [sid for (sid, since), e in zip(entries, exists, strict=True) if not e and since < young]
        if stale:
            self._call(self.r.zrem, INDEX, *stale)
        return alive

    def state(self, session_id: str) -> bytes | None:
        pipe = self.r.pipeline(transaction=False)  # one slot: the checkpoint and its kept segments
        pipe.get(_k(session_id, "state"))
        pipe.hvals(_k(session_id, "kept"))
        raw, kept = self._call(pipe.execute)
        return None if raw is None else bytes(raw) + b"".join(bytes(k) for k in kept)

    def last(self, session_id: str) -> PoseRecord | None:
        return self._newest(session_id, self._call(self.r.xrevrange, _k(session_id, "traj"), count=1))

    @staticmethod
    def _newest(session_id: str, entries: list[Any]) -> PoseRecord | None:
        return PoseRecord.from_compact(session_id, entries[0][1][b"r"]) if entries else None

    @contextmanager
    def frame(self, session_id: str, timeout_s: float) -> Iterator[RedisFrame]:
        lock, token = _k(session_id, "lock"), uuid.uuid4().hex
        expiry_ms = int(1000 * max(60.0, 2 * timeout_s))  # a holder that dies frees the session after this
        deadline = time.monotonic() + timeout_s
        while True:
            # one round trip: the lock, then (read under it when taken) the metadata and newest record
            pipe = self.r.pipeline(transaction=False)
            pipe.set(lock, token, nx=True, px=expiry_ms)
            pipe.get(_k(session_id, "meta"))
            pipe.xrevrange(_k(session_id, "traj"), count=1)
            pipe.exists(_k(session_id, "watched"))
            pipe.get(_k(session_id, "gen"))
            taken, raw_meta, entries, watched, gen = self._call(pipe.execute)
            if raw_meta is None:
                if taken:  # a session that does not exist holds nothing
                    self._release_or_later(lock, staged_key(session_id, token), token)
                raise SessionMissingError(session_id)
            if taken:
                break
            if time.monotonic() > deadline:
                raise TimeoutError("the session is busy with another frame (another replica holds it)")
            time.sleep(_RETRY_S)
        meta = dict(json.loads(raw_meta))
        txn = RedisFrame(self, session_id, token, meta, self._newest(session_id, entries), expiry_ms, bool(watched),
                         (gen or b"0").decode())  # fmt: skip
        try:
            yield txn
        finally:
            if not txn.committed:  # released by the commit otherwise
                self._release_or_later(lock, txn.staged_key, token)

    def _release_or_later(self, lock: str, staged: str, token: str) -> None:
        """Release a lock this process holds; while the store cannot be reached, as soon as it can."""
        try:
            self._script(_RELEASE, [lock, staged], [token])
        except _DOWN:
            with self._unreleased_guard:
                self._unreleased[(lock, staged)] = token
                if self._sweeper is None or not self._sweeper.is_alive():
                    self._sweeper = threading.Thread(target=self._sweep, name="dfvo-redis-unlock", daemon=True)
                    self._sweeper.start()

    def _sweep(self) -> None:
        while not self._closing.wait(_SWEEP_S):
            with self._unreleased_guard:
                pending = dict(self._unreleased)
            for (lock, staged), token in pending.items():
                try:
                    self._script(_RELEASE, [lock, staged], [token])
                except _DOWN_OR_LOADING:
                    break  # still down (or loading its AOF): the next round
                with self._unreleased_guard:
                    self._unreleased.pop((lock, staged), None)
            with self._unreleased_guard:
                if not self._unreleased:
                    self._sweeper = None
                    return

    def unreleased_locks(self) -> int:
        """Locks this process still owes the store a release for (0 once it has answered again)."""
        with self._unreleased_guard:
            return len(self._unreleased)

    def find(self, session_id: str, frame_index: int) -> PoseRecord | None:
        for record in self.trajectory(session_id):
            if record.frame_index == frame_index:
                return record
        return None

    def trajectory(self, session_id: str) -> Iterator[PoseRecord]:
        """Streamed in chunks, oldest first."""
        start = "-"
        while True:
            chunk = self._call(self.r.xrange, _k(session_id, "traj"), min=start, count=500)
            if not chunk:
                return
            for _, fields in chunk:
                yield PoseRecord.from_compact(session_id, fields[b"r"])
            last_id = chunk[-1][0].decode()
            start = "(" + last_id

    def records_after(self, session_id: str, cursor: str | None, limit: int = 500) -> RecordPage:
        """The cursor is the last stream entry's id: a reset deletes the stream, and the entries added after
        it have later ids, so a cursor of before the reset reads them from the new first frame."""
        gen_seen, _, last_id = (cursor or "").partition("/")
        pipe = self.r.pipeline(transaction=False)
        pipe.get(_k(session_id, "gen"))
        pipe.xrange(_k(session_id, "traj"), min="(" + last_id if last_id else "-", count=limit)
        raw_gen, chunk = self._call(pipe.execute)
        gen = (raw_gen or b"0").decode()
        restarted = cursor is not None and gen != gen_seen
        if restarted and last_id:  # reset since the cursor: from the new first frame
            chunk = self._call(self.r.xrange, _k(session_id, "traj"), min="-", count=limit)
        records = [PoseRecord.from_compact(session_id, f[b"r"]) for _, f in chunk]
        after = chunk[-1][0].decode() if chunk else ("" if restarted else last_id)
        return RecordPage(records, f"{gen}/{after}", restarted)

    def set_ground_truth(self, session_id: str, data: bytes, ttl_s: int) -> None:
        self._call(self.r.set, _k(session_id, "gt"), data, ex=ttl_s)  # each commit renews it with the session

    def ground_truth(self, session_id: str) -> bytes | None:
        raw = self._call(self.r.get, _k(session_id, "gt"))
        return None if raw is None else bytes(raw)

    def mark_watched(self, session_id: str, ttl_s: int) -> None:
        self._call(self.r.set, _k(session_id, "watched"), b"1", ex=ttl_s)

    def set_view(self, session_id: str, data: bytes, frame_index: int, generation: str, ttl_s: int) -> bool:
        keys = [_k(session_id, p) for p in ("meta", "view", "gen")]
        return bool(self._call(self._script, _SET_VIEW, keys, [data, ttl_s, frame_index, generation]))

    def view(self, session_id: str) -> bytes | None:
        raw = self._call(self.r.hget, _k(session_id, "view"), "d")
        return None if raw is None else bytes(raw)

    def reset(self, session_id: str) -> None:
        """Drop the trajectory and the checkpoint; the generation counter tells watchers (its TTL: the
        meta key's, renewed by each commit)."""
        keys = [_k(session_id, p) for p in ("state", "traj", "gen", "meta", "view", "kept")]
        self._durable_script(session_id, _RESET, keys, [])

    def delete(self, session_id: str) -> bool:
        parts = ("meta", "state", "traj", "gt", "gen", "view", "watched", "kept")
        removed = self._call(self.r.delete, *(_k(session_id, what) for what in parts))
        self._call(self.r.zrem, INDEX, session_id)  # another slot on a cluster: after the keys
        return bool(removed)

    def lock(self, session_id: str, timeout_s: float) -> AbstractContextManager[None]:
        return _RedisLock(self, session_id, timeout_s)

    def close(self) -> None:
        """Close the pooled connections (a later call opens new ones); locks still owed a release are left
        to their expiry."""
        self._closing.set()
        if self._client is not None:
            self._client.close()

    def ping(self) -> bool:
        try:
            return bool(self.r.ping())
        except (redis.exceptions.RedisError, redis.exceptions.RedisClusterException, StoreUnavailableError):
            return False


class _RedisLock:
    def __init__(self, store: RedisStore, session_id: str, timeout_s: float) -> None:
        self.lock = store.r.lock(_k(session_id, "lock"), timeout=max(60.0, 2 * timeout_s), blocking_timeout=timeout_s)
        self.store = store

    def __enter__(self) -> None:
        if not self.store._call(self.lock.acquire):
            raise TimeoutError("the session is busy with another frame (another replica holds it)")

    def __exit__(self, *exc: object) -> None:
        # expired or Redis went away: the next holder proceeds after the timeout
        with contextlib.suppress(redis.exceptions.LockError, *_DOWN):
            self.lock.release()
