"""Redis store: what must survive a process, shared by replicas.

Keys per session ``s`` (all expire together after the idle TTL):
``dfvo:s:meta`` (JSON), ``dfvo:s:state`` (tracker checkpoint bytes), ``dfvo:s:traj`` (a Redis Stream,
one entry per frame, field ``r`` = the pose record JSON), ``dfvo:s:lock`` (per-session lock for
replicas taking turns). A frame is committed with one MULTI/EXEC: pose and state together.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from contextlib import AbstractContextManager
from typing import Any

import redis

from service.store.base import PoseRecord, StoreUnavailableError

__all__ = ["RedisStore"]

_PREFIX = "dfvo:"
_INDEX = "dfvo:sessions"


def _k(session_id: str, what: str) -> str:
    return f"{_PREFIX}{session_id}:{what}"


class RedisStore:
    backend = "redis"

    def __init__(self, url: str) -> None:
        self.url = url
        self.r = redis.Redis.from_url(url, socket_timeout=5.0, socket_connect_timeout=2.0, retry_on_timeout=True)

    def _call(self, fn: Any, *args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except redis.exceptions.ConnectionError as exc:
            raise StoreUnavailableError(f"Redis at {self.url} is unreachable: {exc}") from exc
        except redis.exceptions.TimeoutError as exc:
            raise StoreUnavailableError(f"Redis at {self.url} timed out: {exc}") from exc

    def _touch(self, pipe: Any, session_id: str, ttl_s: int) -> None:
        for what in ("meta", "state", "traj"):
            pipe.expire(_k(session_id, what), ttl_s)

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
        ids = self._call(self.r.smembers, _INDEX)
        alive = [sid.decode() for sid in ids if self._call(self.r.exists, _k(sid.decode(), "meta"))]
        stale = set(ids) - {a.encode() for a in alive}
        if stale:
            self._call(self.r.srem, _INDEX, *stale)
        return len(alive)

    def state(self, session_id: str) -> bytes | None:
        raw = self._call(self.r.get, _k(session_id, "state"))
        return None if raw is None else bytes(raw)

    def commit(self, session_id: str, record: PoseRecord, state: bytes, ttl_s: int) -> None:
        pipe = self.r.pipeline(transaction=True)
        pipe.xadd(_k(session_id, "traj"), {"r": record.to_compact()})
        pipe.set(_k(session_id, "state"), state)
        self._touch(pipe, session_id, ttl_s)
        self._call(pipe.execute)

    def last(self, session_id: str) -> PoseRecord | None:
        entries = self._call(self.r.xrevrange, _k(session_id, "traj"), count=1)
        return PoseRecord.from_compact(session_id, entries[0][1][b"r"]) if entries else None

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

    def reset(self, session_id: str) -> None:
        self._call(self.r.delete, _k(session_id, "state"), _k(session_id, "traj"))

    def delete(self, session_id: str) -> bool:
        pipe = self.r.pipeline(transaction=True)
        pipe.delete(_k(session_id, "meta"), _k(session_id, "state"), _k(session_id, "traj"))
        pipe.srem(_INDEX, session_id)
        removed, _ = self._call(pipe.execute)
        return bool(removed)

    def lock(self, session_id: str, timeout_s: float) -> AbstractContextManager[None]:
        return _RedisLock(self, session_id, timeout_s)

    def ping(self) -> bool:
        try:
            return bool(self.r.ping())
        except (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError):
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
        with contextlib.suppress(redis.exceptions.LockError, redis.exceptions.ConnectionError):
            self.lock.release()
