"""Sessions and who owns them: create, read, reset, delete, the trajectory, idle expiry of what this
process keeps. Every store call goes through the error mapping (a Redis that cannot be reached is 503
with Retry-After, never 500)."""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

from dfvo_core import DfvoError
from models.recipe import SourceRecipe
from models.registry import DEFAULT_SET, ModelSet, UnknownModelSetError, model_sets, resolve_model_set
from service.api.commit import store_call
from service.api.errors import InvalidParameters, SessionNotFound, TooManySessions
from service.api.pipeline import SessionOptions
from service.api.schemas import SessionCreate
from service.api.settings import Settings
from service.api.store import PoseRecord, SessionStore
from service.api.store.base import RecordPage

__all__ = ["SessionRegistry"]


class SessionRegistry:
    """The sessions in the store, as this process sees them. A session of another API key is reported
    as unknown (no existence leak)."""

    def __init__(self, store: SessionStore, settings: Settings, clock: Callable[[], float] = time.monotonic) -> None:
        self.store, self.settings, self._clock = store, settings, clock
        self._model_dir = Path(settings.model_dir) if settings.model_dir else None
        # session → (its stored request, its options): validating them costs ~0.3 ms a frame
        self._options: dict[str, tuple[dict[str, Any], SessionOptions]] = {}
        # session → when this process last used it (what a session left to expire still holds here is
        # dropped once it has been idle for the TTL)
        self._used: dict[str, float] = {}
        self._next_sweep = clock()

    def options_for(self, request: SessionCreate) -> SessionOptions:
        """The sources a session's options resolve to, from its model set by name only."""
        try:
            model_set = resolve_model_set(request.model_set, self._model_dir)
            recipe = SourceRecipe.resolve(request.depth, request.flow, model_set,
                                          stereo_baseline_m=request.stereo_baseline_m,
                                          precision=self.settings.precision)  # fmt: skip
        except (UnknownModelSetError, DfvoError) as exc:
            raise InvalidParameters(str(exc)) from exc
        return SessionOptions(request, recipe)

    def new_id(self) -> str:
        if store_call(self.store.count) >= self.settings.max_sessions:
            raise TooManySessions(f"the service holds {self.settings.max_sessions} sessions, its limit")
        return uuid.uuid4().hex

    def create(self, session_id: str, options: SessionOptions, owner: str | None) -> None:
        meta: dict[str, Any] = {"request": options.request.model_dump(mode="json"), "owner": owner,
                                "created": time.time()}
        store_call(lambda: self.store.create(session_id, meta, self.settings.session_ttl_s))
        self._options[session_id] = (meta["request"], options)

    def options(self, session_id: str, meta: dict[str, Any] | None, owner: str | None) -> SessionOptions:
        """The options of a session whose metadata is ``meta`` (None: it does not exist)."""
        if meta is None or (meta.get("owner") is not None and meta.get("owner") != owner):
            raise SessionNotFound(f"no session {session_id} (never created, deleted or expired)")
        cached = self._options.get(session_id)
        if cached is None or cached[0] != meta["request"]:  # the store stays the truth
            cached = (meta["request"], self.options_for(SessionCreate.model_validate(meta["request"])))
            self._options[session_id] = cached
        return cached[1]

    def read(self, session_id: str, owner: str | None) -> SessionOptions:
        return self.options(session_id, store_call(lambda: self.store.meta(session_id)), owner)

    def last(self, session_id: str) -> PoseRecord | None:
        return store_call(lambda: self.store.last(session_id))

    def find(self, session_id: str, frame_index: int) -> PoseRecord | None:
        return store_call(lambda: self.store.find(session_id, frame_index))

    def trajectory(self, session_id: str) -> list[PoseRecord]:
        """The session's records in frame order, read whole (a store failure is 503, not a broken stream)."""
        return store_call(lambda: list(self.store.trajectory(session_id)))

    def records_after(self, session_id: str, cursor: str | None) -> RecordPage:
        return store_call(lambda: self.store.records_after(session_id, cursor))

    def set_ground_truth(self, session_id: str, data: bytes) -> None:
        store_call(lambda: self.store.set_ground_truth(session_id, data, self.settings.session_ttl_s))

    def ground_truth(self, session_id: str) -> bytes | None:
        return store_call(lambda: self.store.ground_truth(session_id))

    def state(self, session_id: str) -> bytes | None:
        return store_call(lambda: self.store.state(session_id))

    def reset(self, session_id: str) -> None:
        store_call(lambda: self.store.reset(session_id))

    def delete(self, session_id: str) -> None:
        if not store_call(lambda: self.store.delete(session_id)):
            raise SessionNotFound(f"no session {session_id}")
        self.forget(session_id)

    def count(self) -> int:
        return store_call(self.store.count)

    def ids(self) -> list[str]:
        """Every live session's id, sorted (ownership is checked where a session is read)."""
        return sorted(store_call(self.store.ids))

    def ping(self) -> bool:
        return self.store.ping()

    def forget(self, session_id: str) -> None:
        self._options.pop(session_id, None)
        self._used.pop(session_id, None)

    def touch(self, session_id: str) -> list[str]:
        """Mark a session used; at most once a minute, the sessions idle here for the TTL (their keys in
        the store have expired by then unless another replica kept them alive: those are rebuilt from
        the store on their next frame), for the caller to drop everywhere."""
        now = self._clock()
        self._used[session_id] = now
        if now < self._next_sweep:
            return []
        self._next_sweep = now + 60.0
        return [sid for sid, t in list(self._used.items()) if now - t > self.settings.session_ttl_s]

    def model_sets(self) -> dict[str, ModelSet]:
        return model_sets(self._model_dir)

    def models_ready(self) -> tuple[bool, str]:
        """Whether the default model set's files are there (their contracts are checked when a session
        first uses them)."""
        default = self.model_sets()[DEFAULT_SET]
        missing = [p.name for p in (default.depth, default.flow) if p is not None and not p.is_file()]
        return (False, "missing " + ", ".join(missing)) if missing else (True, "ok")
