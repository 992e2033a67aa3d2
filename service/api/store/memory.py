"""In-process store: single-process use and unit tests (nothing survives the process)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from typing import Any

from service.api.store.base import KeptChange, PoseRecord, RecordPage, SessionMissingError

__all__ = ["MemoryStore"]


class MemoryStore:
    backend = "memory"

    def __init__(self) -> None:
        self._meta: dict[str, dict[str, Any]] = {}
        self._state: dict[str, bytes] = {}
        self._kept: dict[str, dict[str, bytes]] = {}  # the checkpoint's write-once segments (KeptChange)
        self._poses: dict[str, list[PoseRecord]] = {}
        self._expiry: dict[str, float] = {}
        self._generation: dict[str, int] = {}
        self._ground_truth: dict[str, bytes] = {}  # bumped by every reset: a cursor of before it starts again
        self._watched: dict[str, float] = {}  # until when a viewer watches
        self._views: dict[str, tuple[int, bytes]] = {}  # (frame index, view)
        self._locks: dict[str, threading.Lock] = {}
        self._guard = threading.Lock()

    def _expire(self) -> None:
        now = time.monotonic()
        for sid in [s for s, t in self._expiry.items() if t < now]:
            self.delete(sid)

    def create(self, session_id: str, meta: dict[str, Any], ttl_s: int) -> None:
        with self._guard:
            self._meta[session_id] = dict(meta)
            self._poses[session_id] = []
            self._expiry[session_id] = time.monotonic() + ttl_s

    def meta(self, session_id: str) -> dict[str, Any] | None:
        self._expire()
        return self._meta.get(session_id)

    def count(self) -> int:
        return len(self.ids())

    def ids(self) -> list[str]:
        self._expire()
        return list(self._meta)

    def state(self, session_id: str) -> bytes | None:
        with self._guard:
            state = self._state.get(session_id)
            return None if state is None else state + b"".join(self._kept.get(session_id, {}).values())

    def _commit(self, session_id: str, record: PoseRecord, state: bytes, ttl_s: int,
                kept: KeptChange | None = None) -> None:  # fmt: skip
        with self._guard:
            self._poses.setdefault(session_id, []).append(record)
            self._state[session_id] = state
            if kept is not None:
                segments = self._kept.setdefault(session_id, {})
                segments.update(kept.add)
                for name in kept.drop:
                    segments.pop(name, None)
            self._expiry[session_id] = time.monotonic() + ttl_s

    def last(self, session_id: str) -> PoseRecord | None:
        poses = self._poses.get(session_id) or []
        return poses[-1] if poses else None

    def find(self, session_id: str, frame_index: int) -> PoseRecord | None:
        return next((p for p in self._poses.get(session_id, []) if p.frame_index == frame_index), None)

    def trajectory(self, session_id: str) -> Iterator[PoseRecord]:
        yield from list(self._poses.get(session_id, []))

    def records_after(self, session_id: str, cursor: str | None, limit: int = 500) -> RecordPage:
        with self._guard:
            poses = list(self._poses.get(session_id, []))
            generation = self._generation.get(session_id, 0)
        start, restarted = 0, False
        if cursor is not None:
            gen, _, n = cursor.partition(":")
            restarted = int(gen) != generation
            start = 0 if restarted else int(n)
        page = poses[start : start + limit]
        return RecordPage(page, f"{generation}:{start + len(page)}", restarted)

    def set_ground_truth(self, session_id: str, data: bytes, ttl_s: int) -> None:
        with self._guard:
            self._ground_truth[session_id] = data

    def ground_truth(self, session_id: str) -> bytes | None:
        return self._ground_truth.get(session_id)

    def mark_watched(self, session_id: str, ttl_s: int) -> None:
        with self._guard:
            self._watched[session_id] = time.monotonic() + ttl_s

    def is_watched(self, session_id: str) -> bool:
        return self._watched.get(session_id, 0.0) > time.monotonic()

    def set_view(self, session_id: str, data: bytes, frame_index: int, generation: str, ttl_s: int) -> bool:
        with self._guard:
            newest = self._views.get(session_id, (-1, b""))[0]
            current = str(self._generation.get(session_id, 0))
            if session_id not in self._meta or generation != current or frame_index <= newest:
                return False
            self._views[session_id] = (frame_index, data)
            return True

    def view(self, session_id: str) -> bytes | None:
        return self._views.get(session_id, (0, None))[1]

    def reset(self, session_id: str) -> None:
        with self._guard:
            self._views.pop(session_id, None)
            self._generation[session_id] = self._generation.get(session_id, 0) + 1
            self._poses[session_id] = []
            self._state.pop(session_id, None)
            self._kept.pop(session_id, None)

    def delete(self, session_id: str) -> bool:
        with self._guard:
            existed = self._meta.pop(session_id, None) is not None
            self._state.pop(session_id, None)
            self._kept.pop(session_id, None)
            self._poses.pop(session_id, None)
            self._expiry.pop(session_id, None)
            self._ground_truth.pop(session_id, None)
            self._views.pop(session_id, None)
            self._watched.pop(session_id, None)
            return existed

    def lock(self, session_id: str, timeout_s: float) -> AbstractContextManager[None]:
        with self._guard:
            lock = self._locks.setdefault(session_id, threading.Lock())
        return _Held(lock, timeout_s)

    @contextmanager
    def frame(self, session_id: str, timeout_s: float) -> Iterator[_MemoryFrame]:
        if self.meta(session_id) is None:
            raise SessionMissingError(session_id)
        with self.lock(session_id, timeout_s):
            meta = self.meta(session_id)  # deleted while waiting for the lock
            if meta is None:
                raise SessionMissingError(session_id)
            yield _MemoryFrame(self, session_id, meta)

    def close(self) -> None:
        pass

    def ping(self) -> bool:
        return True


class _MemoryFrame:
    def __init__(self, store: MemoryStore, session_id: str, meta: dict[str, Any]) -> None:
        self.store, self.session_id, self.meta = store, session_id, meta
        self.last = store.last(session_id)
        self.watched = store.is_watched(session_id)
        self.generation = str(store._generation.get(session_id, 0))
        self._bulk: bytes | None = None

    def replicated(self) -> None:
        """Nothing to wait for: the process is the store."""

    def stage(self, bulk: bytes) -> None:
        self._bulk = bulk

    def commit(self, record: PoseRecord, state: bytes, ttl_s: int, staged: bool = False,
               kept: KeptChange | None = None) -> None:  # fmt: skip
        if staged:
            if self._bulk is None:
                raise ValueError("commit(staged=True) needs a stage() first")
            state = self._bulk + state
        self.store._commit(self.session_id, record, state, ttl_s, kept)

    def send_commit(self, record: PoseRecord, rest: bytes, ttl_s: int, kept: KeptChange | None = None) -> _Done:
        self.commit(record, rest, ttl_s, staged=True, kept=kept)
        return _Done()


class _Done:
    def wait(self) -> None:
        return None


class _Held:
    def __init__(self, lock: threading.Lock, timeout_s: float) -> None:
        self.lock, self.timeout_s = lock, timeout_s

    def __enter__(self) -> None:
        if not self.lock.acquire(timeout=self.timeout_s):
            raise TimeoutError("the session is busy with another frame")

    def __exit__(self, *exc: object) -> None:
        self.lock.release()
