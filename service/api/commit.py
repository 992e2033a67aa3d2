"""The store seen from the service: every call through one error mapping, and a frame's commit.

A frame's checkpoint is written in two parts (``FrameTxn``): its bulk (the frame's working image and
depth, ~0.6 MB, known once it is measured) is staged while the geometry runs; the commit, a script,
appends the few hundred bytes of the rest, adds the pose and releases the lock, only while the lock is
still this holder's. Its round trip runs while the answer is built, in the same thread. The local map's
kept keyframe images (up to 12 × 0.3 MB at 640×480) are not part of either: each is written once, with
the commit of the frame that kept it, and dropped with the one that let it go (:class:`KeptChange`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import AbstractContextManager, contextmanager
from typing import TypeVar

from dfvo_core import FrameResult, Measurement, OdometryState
from dfvo_core.state import encode_arrays
from service.api.errors import SessionBusy, SessionNotFound, StoreUnavailable
from service.api.schemas import FramePublic, result_to_public
from service.api.store import PoseRecord, StoreUnavailableError
from service.api.store.base import FrameTxn, KeptChange, LockLostError, SessionMissingError
from service.api.view import encode_view

__all__ = ["Committer", "held", "kept_change", "store_call"]

T = TypeVar("T")
log = logging.getLogger("dfvo.service")


def store_call(fn: Callable[[], T]) -> T:
    """Run one store call; a store that cannot be reached is 503 ``store_unavailable`` (Retry-After)."""
    try:
        return fn()
    except StoreUnavailableError as exc:
        raise StoreUnavailable(str(exc)) from exc


@contextmanager
def held(lock: AbstractContextManager[T]) -> Iterator[T]:
    """Enter a store lock: a busy lock, a store failure and a missing session as HTTP errors; always left."""
    try:
        value = lock.__enter__()
    except TimeoutError as exc:
        raise SessionBusy(str(exc)) from exc
    except StoreUnavailableError as exc:
        raise StoreUnavailable(str(exc)) from exc
    except SessionMissingError as exc:
        raise SessionNotFound(f"no session {exc} (never created, deleted or expired)") from exc
    try:
        yield value
    finally:
        lock.__exit__(None, None, None)


def kept_change(before: OdometryState, after: OdometryState) -> KeptChange | None:
    """The kept keyframe images ``after`` holds and ``before`` did not (encoded, to add), and those it
    let go (to drop); None when they are the same (most frames)."""
    old, new = before.kept_images(), after.kept_images()
    add = {name: encode_arrays({}, {name: image}) for name, image in new.items() if name not in old}
    drop = tuple(name for name in old if name not in new)
    return KeptChange(add, drop) if add or drop else None


class Committer:
    """Stages checkpoints and commits frames; two writer threads of its own (one session's staging does
    not hold up another's), shut down by :meth:`close`."""

    def __init__(self, ttl_s: int) -> None:
        self.ttl_s = ttl_s
        self._writes = ThreadPoolExecutor(max_workers=2, thread_name_prefix="dfvo-store")

    def stage(self, txn: FrameTxn, measured: Measurement) -> Future[None]:
        """Start writing the checkpoint's bulk while the frame is tracked (wait on it before leaving the
        lock: nothing staged outlives it)."""
        bulk = encode_arrays({}, measured.checkpoint_arrays())
        return self._writes.submit(txn.stage, bulk)

    def commit(
        self, txn: FrameTxn, session_id: str, state: OdometryState, result: FrameResult, measured: Measurement,
        staged: bool, before: OdometryState,
    ) -> tuple[FramePublic, float]:  # fmt: skip
        """Commit the frame (pose and the state after it, ``before`` the one it was tracked from, whose kept
        images the store holds) and build its answer meanwhile: (answer, seconds spent building the
        trajectory entry). A lock lost in the meantime is 503 session_busy, nothing written."""
        start = time.perf_counter()
        record = PoseRecord.of_result(session_id, result)
        record_s = time.perf_counter() - start
        kept = kept_change(before, state)
        # a failed stage: the whole state
        rest = state.rest_bytes(measured.checkpoint_arrays(), kept_apart=True) if staged else None
        pending = store_call(lambda: txn.send_commit(record, rest, self.ttl_s, kept)) if rest is not None else None
        try:
            public = result_to_public(session_id, result)
        finally:
            try:
                if pending is not None:
                    store_call(pending.wait)
                else:
                    store_call(lambda: txn.commit(record, state.to_bytes(kept_apart=True), self.ttl_s, kept=kept))
            except LockLostError as exc:
                raise SessionBusy(f"{exc}; the frame was not committed, send it again") from exc
        return public, record_s

    def publish_view(self, put: Callable[[bytes], object], result: FrameResult, measured: Measurement) -> None:
        """Store the frame's view for its watchers (``put``), in a writer thread, off the answer's path; best
        effort: a view that cannot be encoded or stored is skipped (the next frame brings another)."""

        def write() -> None:
            try:
                put(encode_view(result.frame_index, measured.prepared.image_work, result.correspondences))
            except (StoreUnavailableError, ValueError) as exc:
                log.debug("the view of frame %d was not stored: %s", result.frame_index, exc)

        self._writes.submit(write)

    def close(self) -> None:
        self._writes.shutdown(wait=True)
