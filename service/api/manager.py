"""The one door from the web layer to blocking work: routes call :class:`SessionManager` through a thread.

It composes the parts, each with one job: :class:`~service.api.sessions.SessionRegistry` (sessions and
ownership), :class:`~service.api.limits.RateLimiter`, :class:`~service.api.decode.Decoder`,
:class:`~service.api.pipeline.FramePipeline` (measure and track) and
:class:`~service.api.commit.Committer` (the store's commit). A frame holds the session's lock (in Redis
across replicas) from reading its state to committing the pose with the new checkpoint. The manager is
made in the app's lifespan and :meth:`close` shuts down its threads and worker processes.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, replace
from functools import partial
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dfvo_core import DfvoError
from models.pool import InferenceError
from models.registry import ModelSet
from service.api.commit import Committer, held, store_call
from service.api.decode import Decoder, FrameUpload
from service.api.errors import FrameOutOfOrder, InvalidFrame, InvalidParameters, ServiceError, SessionNotFound
from service.api.limits import RateLimiter
from service.api.metrics import ServiceMetrics
from service.api.pipeline import FramePipeline
from service.api.schemas import FramePublic, SessionCreate, SessionPublic, pose_public, session_links
from service.api.sessions import SessionRegistry
from service.api.settings import Settings
from service.api.store import PoseRecord, SessionStore, StoreUnavailableError
from service.api.store.base import FrameTxn
from service.api.view import VIEW_TTL_S, WATCH_TTL_S
from service.io.trajectory import read_trajectory

__all__ = ["SessionManager"]


class SessionManager:
    def __init__(self, store: SessionStore, settings: Settings, metrics: ServiceMetrics | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:  # fmt: skip
        self.store, self.settings = store, settings
        self.metrics = metrics or ServiceMetrics()
        self.sessions = SessionRegistry(store, settings, clock)
        self.limits = RateLimiter(settings.max_fps, clock)
        self.decoder = Decoder(settings.max_pixels)
        self.frames = FramePipeline(settings, self.metrics)
        self.committer = Committer(settings.session_ttl_s)

    # -- sessions
    def create(self, request: SessionCreate, owner: str | None = None) -> str:
        options = self.sessions.options_for(request)
        session_id = self.sessions.new_id()
        vo = self.frames.build(session_id, options)  # camera, tracker options and networks checked now
        # the map's "auto" as decided now is kept with the session: a later version that decides otherwise
        # resumes it as it was created, not with a map its checkpoint never had
        tracker = {**request.tracker, "map": {**request.tracker.get("map", {}), "enabled": vo.config.map.on}}
        options = replace(options, request=request.model_copy(update={"tracker": tracker}))
        self.sessions.create(session_id, options, owner)
        self._touch(session_id)
        return session_id

    def request_of(self, session_id: str, owner: str | None = None) -> SessionCreate:
        """The session's options as created; unknown (404) for another key's session."""
        return self.sessions.read(session_id, owner).request

    def describe(self, session_id: str, owner: str | None = None) -> SessionPublic:
        options = self.sessions.read(session_id, owner)
        records = self.sessions.trajectory(session_id)
        last = records[-1] if records else None
        return SessionPublic(
            id=session_id, state=str(last.result["tracking_state"]) if last else "initialising",
            frame_count=len(records), last_frame_index=last.frame_index if last else None,
            last_pose=pose_public(_pose(last)) if last else None, camera=options.request.camera,
            model_set=options.request.model_set, depth=options.request.depth, flow=options.request.flow,
            depth_source=options.recipe.depth_source_name, flow_source=options.recipe.flow_source_name,
            cached_bytes=self.frames.cached_bytes(session_id), links=session_links(session_id),
        )  # fmt: skip

    def list_sessions(self, owner: str | None = None) -> list[SessionPublic]:
        """The caller's sessions: another key's, or one deleted meanwhile, reads as unknown and is left out."""
        found = []
        for session_id in self.sessions.ids():
            try:
                found.append(self.describe(session_id, owner))
            except SessionNotFound:
                continue
        return found

    def trajectory(self, session_id: str, owner: str | None = None) -> list[PoseRecord]:
        self.sessions.read(session_id, owner)
        return self.sessions.trajectory(session_id)

    def watch(self, session_id: str, cursor: str | None, owner: str | None = None) -> Watch:
        """One look of a watcher (the viewer's event stream) at a session: the records committed since
        ``cursor`` by any replica, the cursor after them, and the newest frame index (None: no frames,
        e.g. just reset). 404 once the session is gone."""
        self.sessions.read(session_id, owner)
        page = self.sessions.records_after(session_id, cursor)
        if page.records:
            return Watch(page.records, page.cursor, page.records[-1].frame_index, page.restarted)
        last = self.sessions.last(session_id)
        return Watch(page.records, page.cursor, None if last is None else last.frame_index, page.restarted)

    def mark_watched(self, session_id: str, owner: str | None = None) -> None:
        """A viewer is open on the session: its next frames keep their view (for ``WATCH_TTL_S``)."""
        self.sessions.read(session_id, owner)
        store_call(lambda: self.store.mark_watched(session_id, WATCH_TTL_S))

    def view(self, session_id: str, owner: str | None = None) -> bytes | None:
        """The newest watched frame's view (``service.api.view``), if one is kept."""
        self.sessions.read(session_id, owner)
        return store_call(lambda: self.store.view(session_id))

    def set_ground_truth(self, session_id: str, text: str, owner: str | None = None) -> int:
        """Keep the session's ground truth (a KITTI or TUM trajectory) for its viewer; the number of poses."""
        self.sessions.read(session_id, owner)
        try:
            entries = read_trajectory(text)
        except DfvoError as exc:
            raise InvalidParameters(f"ground truth: {exc}") from exc
        if not entries:
            raise InvalidParameters("ground truth: no poses in the body")
        body = {"frame_index": [int(e.key) for e in entries], "timestamp": [e.timestamp for e in entries],
                "T_w_c_3x4": [e.T_w_c[:3].ravel().tolist() for e in entries]}  # fmt: skip
        self.sessions.set_ground_truth(session_id, json.dumps(body).encode())
        return len(entries)

    def ground_truth(self, session_id: str, owner: str | None = None) -> dict[str, Any] | None:
        self.sessions.read(session_id, owner)
        raw = self.sessions.ground_truth(session_id)
        return None if raw is None else dict(json.loads(raw))

    def reset(self, session_id: str, owner: str | None = None) -> None:
        self.sessions.read(session_id, owner)
        with held(self.store.lock(session_id, self.settings.lock_timeout_s)):
            self.sessions.reset(session_id)
            self.frames.forget(session_id)

    def delete(self, session_id: str, owner: str | None = None) -> None:
        self.sessions.read(session_id, owner)
        self.sessions.delete(session_id)
        self._drop(session_id)

    def count(self) -> int:
        return self.sessions.count()

    def ping(self) -> bool:
        return self.sessions.ping()

    def model_sets(self) -> dict[str, ModelSet]:
        return self.sessions.model_sets()

    def models_ready(self) -> tuple[bool, str]:
        return self.sessions.models_ready()

    def cached_bytes(self, session_id: str) -> int:
        return self.frames.cached_bytes(session_id)

    def _touch(self, session_id: str) -> None:
        for idle in self.sessions.touch(session_id):
            self._drop(idle)

    def _drop(self, session_id: str) -> None:
        """Everything this process keeps of a session."""
        self.sessions.forget(session_id)
        self.frames.drop(session_id)
        self.limits.forget(session_id)

    # -- frames
    def decode(self, part: str, data: bytes) -> Future[NDArray[Any]]:
        return self.decoder.decode(part, data)

    def receive(self, upload: FrameUpload) -> FrameUpload:
        return self.decoder.receive(upload)

    def process(self, session_id: str, upload: FrameUpload, owner: str | None = None) -> FramePublic:
        start = time.perf_counter()
        try:
            public = self._process(session_id, upload, owner)
        except ServiceError as exc:
            self.metrics.rejected.labels(exc.code).inc()
            raise
        if public.replayed:
            self.metrics.replayed.inc()
        else:
            self.metrics.frames.labels(public.method, public.tracking_state).inc()
            for stage, ms in public.timings_ms.items():
                self.metrics.stage.labels(stage).observe(ms / 1e3)
            self.metrics.frame.observe(time.perf_counter() - start)
        return public

    def _process(self, session_id: str, upload: FrameUpload, owner: str | None) -> FramePublic:
        """lock → state → measure → track → commit, with the service's own stages timed beside the
        pipeline's (``service_pipeline`` is what ``dfvo run`` spends on the frame)."""
        upload = self.receive(upload)  # decoding: what the route started, the rest now
        with self._frame_txn(session_id) as txn:
            options = self.sessions.options(session_id, txn.meta, owner)
            self._touch(session_id)
            self.limits.admit(session_id)
            if txn.last is not None and upload.frame_index <= txn.last.frame_index:
                store_call(txn.replicated)  # a frame whose first answer was refused for want of replicas
                return self._replay(session_id, upload.frame_index, txn.last)
            vo = self.frames.pipeline(session_id, options)
            t = {"admitted": time.perf_counter()}
            frame = self.decoder.frame(upload, options.request)
            t["decoded"] = time.perf_counter()
            state = self.frames.state(session_id, txn.last, lambda: self.sessions.state(session_id))
            t["loaded"] = time.perf_counter()
            with _tracking_errors():
                measured = self.frames.measure(session_id, options, state, frame)
                staging = self.committer.stage(txn, measured)  # the checkpoint's bulk, while tracking
                before = state  # what the store holds now (its kept images: the commit writes only the change)
                try:
                    state, result = vo.track(state, measured, frame.translation_norm_m)
                finally:
                    staged = staging.exception() is None  # waits: nothing staged outlives the lock
            t["tracked"] = time.perf_counter()
            public, record_s = self.committer.commit(txn, session_id, state, result, measured, staged, before)
            if txn.watched:  # a viewer is open: the frame's image and correspondences for it
                put = partial(self.store.set_view, session_id, frame_index=result.frame_index,
                              generation=txn.generation, ttl_s=VIEW_TTL_S)  # fmt: skip
                self.committer.publish_view(put, result, measured)
            self.frames.remember(session_id, state, result)
            return _timed(public, upload.received_at, t, record_s)

    def _replay(self, session_id: str, index: int, last: PoseRecord) -> FramePublic:
        """A repeated frame index gets its first answer again; an older one never processed is a 409."""
        seen = self.sessions.find(session_id, index)
        if seen is None:
            raise FrameOutOfOrder(f"frame {index} arrived after frame {last.frame_index} and was never processed")
        return FramePublic.model_validate({**seen.result, "replayed": True})

    def _frame_txn(self, session_id: str) -> AbstractContextManager[FrameTxn]:
        """The session's lock for one frame, with its metadata and newest record (one round trip to
        Redis; an unknown session is 404 at once); the commit releases it, else leaving does."""
        return held(self.store.frame(session_id, self.settings.lock_timeout_s))

    def prefetch(self, session_id: str, upload: FrameUpload, owner: str | None = None) -> None:
        """Start inference of a frame that will be tracked next (WebSocket look-ahead) while the previous
        frame's geometry runs. Best effort: on any problem the frame is measured when it is processed."""
        try:
            options = self.sessions.read(session_id, owner)
            self.frames.prefetch(session_id, options, upload.frame_index,
                                 lambda: self.decoder.frame(upload, options.request),
                                 lambda: self.sessions.last(session_id) is not None)  # fmt: skip
        except (ServiceError, DfvoError, InferenceError, StoreUnavailableError):
            return

    def measures_ahead(self, session_id: str) -> bool:
        """Whether frames read ahead of a session are worth a prefetch (its measurements come from a pool)."""
        return self.frames.pooled(session_id)

    def close(self) -> None:
        """Shut down the decoder and store-writer threads and the inference worker processes, then close
        the store's connections."""
        self.frames.close()
        self.decoder.close()
        self.committer.close()
        self.store.close()


@dataclass(frozen=True)
class Watch:
    records: list[PoseRecord]  # oldest first
    cursor: str | None  # where the next look starts
    newest_index: int | None  # the session's newest frame (None: it has none)
    restarted: bool = False  # reset since the cursor: ``records`` start from its first frame


@contextmanager
def _tracking_errors() -> Iterator[None]:
    """Bad input the core refuses (wrong depth size, flow, order) is 422 invalid_frame."""
    try:
        yield
    except DfvoError as exc:
        raise InvalidFrame(str(exc)) from exc


def _pose(record: PoseRecord) -> NDArray[np.float64]:
    T = np.eye(4)
    T[:3, :4] = np.array(record.pose_3x4).reshape(3, 4)
    return T


def _timed(public: FramePublic, received_at: float, t: dict[str, float], record_s: float) -> FramePublic:
    """The service's own stages beside the tracker's: ``service_admit`` (arrival → the lock held with the
    session's options and newest pose: the hop to this thread, the lock's round trip), ``service_decode``
    (waiting for the images), ``service_state_load``, ``service_pipeline`` (measure and track),
    ``service_record`` (the trajectory entry), ``service_commit`` (the commit, run while the answer is
    built) and ``service_overhead``: arrival → answer ready, less the pipeline (what a client waits beyond
    it is the transport)."""
    now = time.perf_counter()
    ms = public.timings_ms
    ms["service_admit"] = 1e3 * (t["admitted"] - received_at)
    ms["service_decode"] = 1e3 * (t["decoded"] - t["admitted"])
    ms["service_state_load"] = 1e3 * (t["loaded"] - t["decoded"])
    ms["service_pipeline"] = 1e3 * (t["tracked"] - t["loaded"])
    ms["service_record"] = 1e3 * record_s
    ms["service_commit"] = 1e3 * (now - t["tracked"]) - ms["service_record"]
    ms["service_overhead"] = 1e3 * (now - received_at) - ms["service_pipeline"]
    return public

