"""Redis store: what must survive a process, shared by replicas.

Keys per session ``s`` (all expire together after the idle TTL):
``dfvo:s:meta`` (JSON), ``dfvo:s:state`` (tracker checkpoint bytes), ``dfvo:s:traj`` (a Redis Stream,
one entry per frame, field ``r`` = the compact pose record), ``dfvo:s:lock`` (per-session lock for
replicas taking turns, holding its holder's random token).

A frame costs three round trips: taking the lock reads the newest record in the same pipeline; while
the frame is tracked, the bulk of its checkpoint (~0.6 MB of arrays) is staged under the holder's own
key; then one script appends the rest of the checkpoint, moves it into place, adds the pose and
releases the lock atomically, only while the lock still holds the caller's token (a replica whose
lock expired cannot overwrite its successor's frames). Only the last carries the answer's latency.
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

from service.api.store.base import LockLostError, PoseRecord, RecordPage, SessionMissingError, StoreUnavailableError

__all__ = ["RedisStore"]

_PREFIX = "dfvo:"
_INDEX = "dfvo:sessions"


def _staged(session_id: str, token: str) -> str:
    """The key a lock holder stages its checkpoint's bulk under."""
    return _k(session_id, f"state:{token}")


def _k(session_id: str, what: str) -> str:
    return f"{_PREFIX}{session_id}:{what}"


# The state blob (~0.6 MB) is SET under a key of the holder's own first (staged while the frame is
# tracked, or in the same MULTI as this script), which the script moves into place (RENAME: no copy)
# only while the lock holds the token: a blob passed to a script as an argument is copied twice
# (~1.5 ms more per frame). A staged bulk gets the checkpoint's rest appended (a few hundred bytes).
# KEYS: lock, traj, state, meta, staged state, ground truth, reset generation;
# ARGV: token, record, ttl (s), rest ('' = none).
# 1 = committed, 0 = lock lost, -1 = the staged bulk is gone
_COMMIT = """
if redis.call('get', KEYS[1]) ~= ARGV[1] then
  redis.call('del', KEYS[5])
  return 0
end
if ARGV[4] ~= '' then
  if redis.call('exists', KEYS[5]) == 0 then return -1 end
  redis.call('append', KEYS[5], ARGV[4])
end
redis.call('rename', KEYS[5], KEYS[3])
redis.call('xadd', KEYS[2], '*', 'r', ARGV[2])
for _, i in ipairs({2, 3, 4, 6, 7}) do redis.call('expire', KEYS[i], ARGV[3]) end
redis.call('del', KEYS[1])
return 1
"""
# KEYS: lock, staged state; ARGV: token
_RELEASE = """
redis.call('del', KEYS[2])
if redis.call('get', KEYS[1]) == ARGV[1] then return redis.call('del', KEYS[1]) end
return 0
"""
_RETRY_S = 0.02  # polling interval while another holder has the lock
_SWEEP_S = 0.25  # how often locks left behind by a store outage are retried
_DOWN = (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError)


class RedisStore:
    backend = "redis"

    def __init__(self, url: str) -> None:
        self.url = url
        self.r = redis.Redis.from_url(url, socket_timeout=5.0, socket_connect_timeout=2.0, retry_on_timeout=True)
        self._commit = self.r.register_script(_COMMIT)
        self._release = self.r.register_script(_RELEASE)
        # locks this process holds but could not release (the store was down): released as soon as it
        # answers again, by a thread of their own, so that a restarted Redis (its AOF keeps the lock
        # with its 60 s expiry) does not keep the session busy until then; the token fences as before
        self._unreleased: dict[tuple[str, str], str] = {}
        self._unreleased_guard = threading.Lock()
        self._sweeper: threading.Thread | None = None
        self._closing = threading.Event()

    def _call(self, fn: Any, *args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except redis.exceptions.ConnectionError as exc:
            raise StoreUnavailableError(f"Redis at {self.url} is unreachable: {exc}") from exc
        except redis.exceptions.TimeoutError as exc:
            raise StoreUnavailableError(f"Redis at {self.url} timed out: {exc}") from exc

    def create(self, session_id: str, meta: dict[str, Any], ttl_s: int) -> None:
        pipe = self.r.pipeline(transaction=True)
        pipe.set(_k(session_id, "meta"), json.dumps(meta), ex=ttl_s)
        pipe.delete(_k(session_id, "state"), _k(session_id, "traj"))
        pipe.sadd(_INDEX, session_id)
        self._call(pipe.execute)

    def meta(self, session_id: str) -> dict[str, Any] | None:
        raw = self._call(self.r.get, _k(session_id, "meta"))
        return None if raw is None else dict(json.loads(raw))

    def count(self) -> int:
        return len(self.ids())

    def ids(self) -> list[str]:
        """The index less the sessions whose keys expired (pruned from it on the way)."""
        ids = self._call(self.r.smembers, _INDEX)
        alive = [sid.decode() for sid in ids if self._call(self.r.exists, _k(sid.decode(), "meta"))]
        stale = set(ids) - {a.encode() for a in alive}
        if stale:
            self._call(self.r.srem, _INDEX, *stale)
        return alive

    def state(self, session_id: str) -> bytes | None:
        raw = self._call(self.r.get, _k(session_id, "state"))
        return None if raw is None else bytes(raw)

    def last(self, session_id: str) -> PoseRecord | None:
        return self._newest(session_id, self._call(self.r.xrevrange, _k(session_id, "traj"), count=1))

    @staticmethod
    def _newest(session_id: str, entries: list[Any]) -> PoseRecord | None:
        return PoseRecord.from_compact(session_id, entries[0][1][b"r"]) if entries else None

    @contextmanager
    def frame(self, session_id: str, timeout_s: float) -> Iterator[_RedisFrame]:
        lock, token = _k(session_id, "lock"), uuid.uuid4().hex
        expiry_ms = int(1000 * max(60.0, 2 * timeout_s))  # a holder that dies frees the session after this
        deadline = time.monotonic() + timeout_s
        while True:
            # one round trip: the lock, then (read under it when taken) the metadata and newest record
            pipe = self.r.pipeline(transaction=False)
            pipe.set(lock, token, nx=True, px=expiry_ms)
            pipe.get(_k(session_id, "meta"))
            pipe.xrevrange(_k(session_id, "traj"), count=1)
            taken, raw_meta, entries = self._call(pipe.execute)
            if raw_meta is None:
                if taken:  # a session that does not exist holds nothing
                    self._release_or_later(lock, _staged(session_id, token), token)
                raise SessionMissingError(session_id)
            if taken:
                break
            if time.monotonic() > deadline:
                raise TimeoutError("the session is busy with another frame (another replica holds it)")
            time.sleep(_RETRY_S)
        meta = dict(json.loads(raw_meta))
        txn = _RedisFrame(self, session_id, token, meta, self._newest(session_id, entries), expiry_ms)
        try:
            yield txn
        finally:
            if not txn.committed:  # released by the commit otherwise
                self._release_or_later(lock, txn.staged_key, token)

    def _release_or_later(self, lock: str, staged: str, token: str) -> None:
        """Release a lock this process holds; while the store cannot be reached, as soon as it can."""
        try:
            self._release(keys=[lock, staged], args=[token])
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
                    self._release(keys=[lock, staged], args=[token])
                except (*_DOWN, redis.exceptions.ResponseError):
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

    def reset(self, session_id: str) -> None:
        """Drop the trajectory and the checkpoint; the generation counter tells watchers (its TTL: the
        meta key's, renewed by each commit)."""
        pipe = self.r.pipeline(transaction=True)
        pipe.delete(_k(session_id, "state"), _k(session_id, "traj"))
        pipe.incr(_k(session_id, "gen"))
        pipe.pttl(_k(session_id, "meta"))
        *_, ttl_ms = self._call(pipe.execute)
        if ttl_ms and ttl_ms > 0:
            self._call(self.r.pexpire, _k(session_id, "gen"), ttl_ms)

    def delete(self, session_id: str) -> bool:
        pipe = self.r.pipeline(transaction=True)
        pipe.delete(*(_k(session_id, what) for what in ("meta", "state", "traj", "gt", "gen")))
        pipe.srem(_INDEX, session_id)
        removed, _ = self._call(pipe.execute)
        return bool(removed)

    def lock(self, session_id: str, timeout_s: float) -> AbstractContextManager[None]:
        return _RedisLock(self, session_id, timeout_s)

    def close(self) -> None:
        """Close the pooled connections (a later call opens new ones); locks still owed a release are left
        to their expiry."""
        self._closing.set()
        self.r.close()

    def ping(self) -> bool:
        try:
            return bool(self.r.ping())
        except (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError):
            return False


class _RedisFrame:
    def __init__(self, store: RedisStore, session_id: str, token: str, meta: dict[str, Any],
                 last: PoseRecord | None, expiry_ms: int) -> None:  # fmt: skip
        self.store, self.session_id, self.token, self.meta, self.last = store, session_id, token, meta, last
        self.staged_key = _staged(session_id, token)
        # the commit script's keys
        self.keys = [_k(session_id, what) for what in ("lock", "traj", "state", "meta")]
        self.keys += [self.staged_key, _k(session_id, "gt"), _k(session_id, "gen")]
        self.expiry_ms = expiry_ms
        self.committed = False

    def stage(self, bulk: bytes) -> None:
        # lives no longer than the lock: a holder that dies leaves nothing behind for long
        self.store._call(self.store.r.set, self.staged_key, bulk, px=self.expiry_ms)

    def commit(self, record: PoseRecord, state: bytes, ttl_s: int, staged: bool = False) -> None:
        args: list[str | bytes | int] = [self.token, record.to_compact(), ttl_s, state if staged else b""]
        if staged and not state:
            raise ValueError("a staged commit needs the checkpoint's rest")
        for attempt in range(2):
            # EVALSHA directly: a Script object in a pipeline costs a SCRIPT EXISTS round trip per call
            pipe = self.store.r.pipeline(transaction=not staged)
            if not staged:
                pipe.set(self.staged_key, state, ex=ttl_s)
            pipe.evalsha(self.store._commit.sha, len(self.keys), *self.keys, *args)
            try:
                done = self.store._call(pipe.execute)[-1]
                break
            except redis.exceptions.NoScriptError:  # a restarted Redis forgot it: load it, commit again
                if attempt:
                    raise
                self.store._call(self.store.r.script_load, _COMMIT)
        self._check(done)

    def _check(self, done: int) -> None:
        if done == -1:
            raise LockLostError(f"the staged checkpoint of session {self.session_id} is gone (Redis restarted?)")
        if not done:
            raise LockLostError(f"the lock of session {self.session_id} expired before its frame was committed")
        self.committed = True

    def send_commit(self, record: PoseRecord, rest: bytes, ttl_s: int) -> _PendingCommit:
        if not rest:
            raise ValueError("a staged commit needs the checkpoint's rest")
        pool = self.store.r.connection_pool
        conn = self.store._call(pool.get_connection)  # connects when the pool has none: may fail
        try:
            self.store._call(conn.send_command, "EVALSHA", self.store._commit.sha, len(self.keys), *self.keys,
                             self.token, record.to_compact(), ttl_s, rest)  # fmt: skip
        except BaseException:
            pool.release(conn)
            raise
        return _PendingCommit(self, conn, (record, rest, ttl_s))


class _PendingCommit:
    """A commit script sent on a connection taken from the pool, its reply not read yet."""

    def __init__(self, txn: _RedisFrame, conn: Any, args: tuple[PoseRecord, bytes, int]) -> None:
        self.txn, self.conn, self.args = txn, conn, args

    def wait(self) -> None:
        store = self.txn.store
        try:
            done = store._call(self.conn.read_response)
        except redis.exceptions.NoScriptError:  # a restarted Redis forgot the script: nothing ran
            done = None
        finally:
            store.r.connection_pool.release(self.conn)
        if done is None:
            self.txn.commit(*self.args, staged=True)  # loads it and commits
        else:
            self.txn._check(done)


class _RedisLock:
    def __init__(self, store: RedisStore, session_id: str, timeout_s: float) -> None:
        self.lock = store.r.lock(_k(session_id, "lock"), timeout=max(60.0, 2 * timeout_s), blocking_timeout=timeout_s)
        self.store = store

    def __enter__(self) -> None:
        if not self.store._call(self.lock.acquire):
            raise TimeoutError("the session is busy with another frame (another replica holds it)")

    def __exit__(self, *exc: object) -> None:
        # expired or Redis went away: the next holder proceeds after the timeout
        with contextlib.suppress(redis.exceptions.LockError, redis.exceptions.ConnectionError):
            self.lock.release()
