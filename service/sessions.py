"""Sessions: per-session tracker state kept in the store, frames processed in order, one at a time.

This is the one door from the web layer to blocking work: routes call ``SessionManager`` through a
thread, and the manager holds the session's lock (in Redis across replicas) while it loads the
checkpoint, measures depth and flow, tracks, and commits the pose with the new checkpoint.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np
from numpy.typing import NDArray

from dfvo_core import DfvoConfig, DfvoError, Frame, Intrinsics, Measurement, OdometryState, VisualOdometry
from dfvo_core.sources import DisFlow, SensorDepth, StereoDepth
from dfvo_core.sources.base import DepthSource, FlowSource
from dfvo_core.state import encode_arrays
from models.contract import ContractError
from models.pool import InferenceError, InferencePool, InferenceResult, PoolBusyError
from models.registry import DEFAULT_SET, ModelSet, UnknownModelSetError, model_sets, resolve_model_set
from service.errors import (
    FrameOutOfOrder,
    FrameRateExceeded,
    InvalidFrame,
    InvalidParameters,
    ServiceError,
    SessionBusy,
    SessionNotFound,
    StoreUnavailable,
    TooManySessions,
)
from service.metrics import ServiceMetrics
from service.runner import DIS_PRESETS, FlowKind
from service.schemas import DepthMode, FlowMode, FramePublic, SessionCreate, result_to_public
from service.settings import Settings
from service.store import PoseRecord, SessionStore, StoreUnavailableError
from service.store.base import FrameTxn, LockLostError, SessionMissingError

__all__ = ["FrameUpload", "SessionManager", "decode_image"]

T = TypeVar("T")


Decoding = Mapping[str, "Future[NDArray[Any]]"]  # part (image, right, depth) → its image, being decoded
_PARTS = {"image": "image", "right": "right image", "depth": "depth image"}  # part → how errors name it


@dataclass(frozen=True)
class FrameUpload:
    frame_index: int
    timestamp: float | None
    image: bytes
    right: bytes | None = None
    depth: bytes | None = None
    received_at: float = field(default_factory=time.perf_counter)  # the moment all its bytes were in
    # set by SessionManager.receive: the decodes already running (else processing starts them)
    decoding: Decoding | None = field(default=None, repr=False, compare=False)


_DECODER = ThreadPoolExecutor(max_workers=2, thread_name_prefix="dfvo-decode")
# stages a frame's checkpoint while it is tracked (not the decoder threads: a frame read ahead may be
# decoding there); two, so that one session's staging does not hold up another's
_STORE_WRITES = ThreadPoolExecutor(max_workers=2, thread_name_prefix="dfvo-store")


def decode_image(data: bytes, what: str, max_pixels: int, depth: bool = False) -> NDArray[Any]:
    """Decode JPEG/PNG bytes; a clear error for empty, corrupt, truncated or oversized images."""
    if not data:
        raise InvalidFrame(f"{what} is empty")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InvalidFrame(f"{what} cannot be decoded (corrupt, truncated or not JPEG/PNG)")
    image = np.asarray(image)
    if image.shape[0] * image.shape[1] > max_pixels:
        raise InvalidFrame(f"{what} has {image.shape[1]}x{image.shape[0]} pixels, more than the limit {max_pixels}")
    if depth:
        if image.ndim != 2:
            raise InvalidFrame(f"{what} must be a single-channel depth image")
        return image
    if image.dtype == np.uint16:
        image = np.right_shift(image, 8).astype(np.uint8)
    if image.ndim == 3 and image.shape[2] == 4:
        image = image[:, :, :3]
    return np.ascontiguousarray(image, dtype=np.uint8)


@contextmanager
def _held(lock: AbstractContextManager[T]) -> Iterator[T]:
    """Enter a store lock, a busy lock and a store failure as HTTP errors; always left."""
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


class SessionManager:
    def __init__(self, store: SessionStore, settings: Settings, metrics: ServiceMetrics | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:  # fmt: skip
        self.store = store
        self._clock = clock  # seconds, for rate limits and idle sessions
        self.settings = settings
        self.metrics = metrics or ServiceMetrics()
        self._pipelines: dict[str, VisualOdometry] = {}
        # the last state this process committed per session: skips decoding the checkpoint when this
        # process served the previous frame too (the store stays the truth: the frame index must match)
        self._states: dict[str, OdometryState] = {}
        self._pools: dict[Any, InferencePool] = {}
        # per session: the last prepared frame (index, working image) and a frame measured ahead
        self._prepared: dict[str, tuple[int, NDArray[np.uint8]]] = {}
        # per session: frames measured ahead, by frame index → (ref index, prepared frame, inference)
        self._ahead: dict[str, dict[int, tuple[int, Any, Future[InferenceResult]]]] = {}
        self._networks: dict[tuple[str, str], object] = {}
        self._validated: set[tuple[str, str]] = set()
        self._buckets: dict[str, tuple[float, float]] = {}  # session → (tokens, last refill)
        # session → (its stored request, parsed): validating the options costs ~0.3 ms a frame
        self._requests: dict[str, tuple[dict[str, Any], SessionCreate]] = {}
        # session → when this process last used it: what a session left to expire in the store
        # (never deleted) still holds here is dropped once it has been idle for the TTL
        self._used: dict[str, float] = {}
        self._next_sweep = clock()
        self._rate_lock = threading.Lock()
        self._model_dir = Path(settings.model_dir) if settings.model_dir else None

    # -- sessions
    def create(self, request: SessionCreate, owner: str | None = None) -> str:
        try:
            if self.store.count() >= self.settings.max_sessions:
                raise TooManySessions(f"the service holds {self.settings.max_sessions} sessions, its limit")
            session_id = uuid.uuid4().hex
            self._build(session_id, request)  # validates camera and tracker options now, not at the first frame
            meta = {"request": request.model_dump(mode="json"), "owner": owner, "created": time.time()}
            self.store.create(session_id, meta, self.settings.session_ttl_s)
        except StoreUnavailableError as exc:
            raise StoreUnavailable(str(exc)) from exc
        self._touch(session_id)
        return session_id

    def request_of(self, session_id: str, owner: str | None = None) -> tuple[SessionCreate, dict[str, Any]]:
        """The session's options; another key's session is reported as unknown (no existence leak)."""
        meta = self._call(self.store.meta, session_id)
        return self._request(session_id, meta, owner), meta

    def _request(self, session_id: str, meta: dict[str, Any] | None, owner: str | None) -> SessionCreate:
        if meta is None or (meta.get("owner") is not None and meta.get("owner") != owner):
            raise SessionNotFound(f"no session {session_id} (never created, deleted or expired)")
        cached = self._requests.get(session_id)
        if cached is None or cached[0] != meta["request"]:  # the store stays the truth
            cached = (meta["request"], SessionCreate.model_validate(meta["request"]))
            self._requests[session_id] = cached
        return cached[1]

    def _build(self, session_id: str, request: SessionCreate) -> VisualOdometry:
        cam = request.camera
        try:
            camera = Intrinsics.from_values([cam.fx, cam.fy, cam.cx, cam.cy, *cam.distortion], cam.width, cam.height)
            config = DfvoConfig().merged({"image": {"width": request.working_width, "height": request.working_height}})
            if request.depth in (DepthMode.STEREO, DepthMode.IMAGE):  # sensor depth: no CNN crop
                config = config.merged({"depth": {"crop": [[0.0, 1.0], [0.0, 1.0]]}})
            config = config.merged(request.tracker)
            depth_model, flow_model = self._model_files(request)
            depth: DepthSource | None = None
            flow: FlowSource = DisFlow(DIS_PRESETS[FlowKind(self._dis_name(request))])
            if request.depth is DepthMode.STEREO:
                assert request.stereo_baseline_m is not None
                depth = StereoDepth(request.stereo_baseline_m)
            elif request.depth is DepthMode.IMAGE:
                depth = SensorDepth()
            if self.settings.workers:
                # inference runs in the workers (from the same model files): check them once here,
                # this process keeps only the geometry
                for path, kind in ((depth_model, "depth"), (flow_model, "flow")):
                    if path is not None and (str(path), kind) not in self._validated:
                        self._load_network(path, kind)
                        self._validated.add((str(path), kind))
            else:
                if depth_model is not None:
                    depth = self._network(depth_model, "depth")  # type: ignore[assignment]
                if flow_model is not None:
                    flow = self._network(flow_model, "flow")  # type: ignore[assignment]
            vo = VisualOdometry(camera, flow, depth, config)
        except (DfvoError, ContractError) as exc:
            raise InvalidParameters(f"invalid session options: {exc}") from exc
        self._pipelines[session_id] = vo
        return vo

    def _model_files(self, request: SessionCreate) -> tuple[Path | None, Path | None]:
        """(depth model, flow model) of the session: from its model set, by name only."""
        try:
            model_set = resolve_model_set(request.model_set, self._model_dir)
        except UnknownModelSetError as exc:
            raise InvalidParameters(str(exc)) from exc
        depth = model_set.depth if request.depth is DepthMode.MODEL else None
        if request.depth is DepthMode.MODEL and depth is None:
            raise InvalidParameters(f"model set '{model_set.name}' has no depth model; use depth 'none' or 'stereo'")
        flow = model_set.flow if request.flow is FlowMode.MODEL else None
        return depth, flow

    def sources_of(self, request: SessionCreate) -> tuple[str, str]:
        """What measures the session's depth and flow: a network file's name, or the classical method
        (``flow: model`` on a set without a flow network is DIS)."""
        depth_model, flow_model = self._model_files(request)
        depth = depth_model.name if depth_model else {DepthMode.STEREO: "stereo-sgbm", DepthMode.IMAGE: "depth-images",
                                                      DepthMode.NONE: "none"}[request.depth]  # fmt: skip
        return depth, flow_model.name if flow_model else self._dis_name(request)

    def model_sets(self) -> dict[str, ModelSet]:
        return model_sets(self._model_dir)

    def models_ready(self) -> tuple[bool, str]:
        """Whether the default model set's files are there (their contracts are checked when a session
        first uses them)."""
        default = self.model_sets()[DEFAULT_SET]
        missing = [p.name for p in (default.depth, default.flow) if p is not None and not p.is_file()]
        return (False, "missing " + ", ".join(missing)) if missing else (True, "ok")

    @staticmethod
    def _dis_name(request: SessionCreate) -> str:
        return "dis" if request.flow is FlowMode.MODEL else str(request.flow)

    def _load_network(self, path: Path, kind: str) -> object:
        """Load a network file, checking its contract (ContractError names the wrong field)."""
        from models.runtime import Precision, RuntimeOptions
        from models.sources import OnnxDepth, OnnxFlow

        options = RuntimeOptions(precision=Precision(self.settings.precision))
        return OnnxDepth(path, options) if kind == "depth" else OnnxFlow(path, options)

    def _network(self, path: Path, kind: str) -> object:
        """One loaded network per file and process, shared by the sessions (ONNX Runtime sessions are
        safe to run from several threads)."""
        key = (str(path), kind)
        if key not in self._networks:
            self._networks[key] = self._load_network(path, kind)
        return self._networks[key]

    def _pipeline(self, session_id: str, request: SessionCreate) -> VisualOdometry:
        return self._pipelines.get(session_id) or self._build(session_id, request)

    def trajectory(self, session_id: str, owner: str | None = None) -> list[PoseRecord]:
        """The session's records in frame order (a store that cannot be reached is 503, not a broken stream)."""
        self.request_of(session_id, owner)
        return self._call(lambda: list(self.store.trajectory(session_id)))  # type: ignore[no-any-return]

    def _call(self, fn: Any, *args: Any) -> Any:
        try:
            return fn(*args)
        except StoreUnavailableError as exc:
            raise StoreUnavailable(str(exc)) from exc

    def reset(self, session_id: str, owner: str | None = None) -> None:
        self.request_of(session_id, owner)
        with self._locked(session_id):
            self._call(self.store.reset, session_id)
            self._forget(session_id)

    def delete(self, session_id: str, owner: str | None = None) -> None:
        self.request_of(session_id, owner)
        if not self._call(self.store.delete, session_id):
            raise SessionNotFound(f"no session {session_id}")
        self._drop(session_id)

    def _drop(self, session_id: str) -> None:
        """Everything this process keeps of a session."""
        self._pipelines.pop(session_id, None)
        self._forget(session_id)
        self._buckets.pop(session_id, None)
        self._requests.pop(session_id, None)
        self._used.pop(session_id, None)

    def _touch(self, session_id: str) -> None:
        """Mark a session used; at most once a minute, drop the sessions idle here for the TTL (their
        keys in the store have expired by then unless another replica kept them alive: those are
        rebuilt from the store on their next frame)."""
        now = self._clock()
        self._used[session_id] = now
        if now < self._next_sweep:
            return
        self._next_sweep = now + 60.0
        idle = [sid for sid, t in list(self._used.items()) if now - t > self.settings.session_ttl_s]
        for sid in idle:
            self._drop(sid)

    def cached_bytes(self, session_id: str) -> int:
        """Bytes of the arrays this process keeps for a session: the checkpoint state, the last
        prepared frame and frames measured ahead (what one more session costs, allocator aside)."""
        seen: dict[int, int] = {}

        def add(a: object) -> None:
            if isinstance(a, np.ndarray):
                seen[id(a)] = a.nbytes

        state = self._states.get(session_id)
        if state is not None:
            add(state.image_ref_work)
            add(state.tracker.depth_ref_hw)
            add(state.tracker.mono_depth_ref_hw)
        prepared = self._prepared.get(session_id)
        if prepared is not None:
            add(prepared[1])
        for _, frame, _ in self._ahead.get(session_id, {}).values():
            for name in ("image_native", "image_work", "right_native", "depth_native_m"):
                add(getattr(frame, name, None))
        return sum(seen.values())

    def _forget(self, session_id: str) -> None:
        """Drop what this process cached of a session's history (after a reset or delete)."""
        self._states.pop(session_id, None)
        self._prepared.pop(session_id, None)
        self._ahead.pop(session_id, None)

    def _locked(self, session_id: str) -> AbstractContextManager[None]:
        """The session's lock (Redis-backed across replicas); busy and store failures become HTTP errors."""
        return _held(self.store.lock(session_id, self.settings.lock_timeout_s))

    def _frame_txn(self, session_id: str) -> AbstractContextManager[FrameTxn]:
        """The session's lock for one frame, with its metadata and newest record (one round trip to
        Redis; an unknown session is 404 at once); the commit releases it, else leaving does."""
        return _held(self.store.frame(session_id, self.settings.lock_timeout_s))

    # -- frames
    def decode(self, part: str, data: bytes) -> Future[NDArray[Any]]:
        """Start decoding one part of a frame (``image``, ``right`` or ``depth``) in the decoder threads."""
        return _DECODER.submit(decode_image, data, _PARTS[part], self.settings.max_pixels, part == "depth")

    def receive(self, upload: FrameUpload) -> FrameUpload:
        """The frame with all its images decoding (those of ``upload.decoding`` already are): routes
        call this the moment a frame's bytes are in, so decoding runs beside the hop to a worker thread
        and the store round trips. Decoding errors surface when the frame is processed; a frame of an
        unknown session costs a decode (~3-9 ms of CPU), never the pipeline."""
        return replace(upload, decoding=self._decode_async(upload))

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

    def _admit(self, session_id: str) -> None:
        """Token bucket per session (this replica): ``max_fps`` sustained, bursts of two seconds."""
        rate = self.settings.max_fps
        if rate is None:
            return
        now = self._clock()
        with self._rate_lock:
            tokens, last = self._buckets.get(session_id, (2.0 * rate, now))
            tokens = min(2.0 * rate, tokens + (now - last) * rate)
            if tokens < 1.0:
                self._buckets[session_id] = (tokens, now)
                raise FrameRateExceeded(f"more than {rate:g} frames per second for this session; slow down")
            self._buckets[session_id] = (tokens - 1.0, now)

    def _process(self, session_id: str, upload: FrameUpload, owner: str | None) -> FramePublic:
        upload = self.receive(upload)  # decoding: what the route started, the rest now
        with self._frame_txn(session_id) as txn:
            request = self._request(session_id, txn.meta, owner)
            self._touch(session_id)
            self._admit(session_id)
            last = txn.last
            if last is not None and upload.frame_index <= last.frame_index:
                seen = self._call(self.store.find, session_id, upload.frame_index)
                if seen is None:
                    raise FrameOutOfOrder(
                        f"frame {upload.frame_index} arrived after frame {last.frame_index} and was never processed"
                    )
                return FramePublic.model_validate({**seen.result, "replayed": True})
            vo = self._pipeline(session_id, request)
            t_decode = time.perf_counter()
            frame = self._frame(request, upload)
            t_state = time.perf_counter()
            cached = self._states.get(session_id)
            if (
                cached is not None
                and last is not None
                and cached.tracker.frame_index == last.frame_index
                and cached.tracker.T_w_ref[:3].ravel().tolist() == last.pose_3x4  # same history (no reset elsewhere)
            ):
                state = cached
            else:
                blob = self._call(self.store.state, session_id)
                state = OdometryState.from_bytes(blob) if blob else OdometryState()
            t_track = time.perf_counter()
            try:
                if self.settings.workers:
                    measured = self._measure_pooled(session_id, request, vo, state, frame)
                else:
                    measured = vo.measure(state, frame)
                # the checkpoint's bulk (this frame's image and depth) goes to the store while the
                # geometry runs: the commit after it carries a few hundred bytes
                bulk = measured.checkpoint_arrays()
                staging = _STORE_WRITES.submit(lambda: txn.stage(encode_arrays({}, bulk)))
                try:
                    state, result = vo.track(state, measured, frame.translation_norm_m)
                finally:
                    staged = staging.exception() is None  # waits: nothing staged outlives the lock
            except DfvoError as exc:
                raise InvalidFrame(str(exc)) from exc
            t_done = time.perf_counter()
            record = PoseRecord.of_result(session_id, result)
            t_commit = time.perf_counter()
            rest = state.rest_bytes(bulk) if staged else None  # a failed stage: the whole state now
            ttl = self.settings.session_ttl_s
            # the commit's round trip runs while the answer is built (~0.5 ms each), in this thread
            pending = self._call(txn.send_commit, record, rest, ttl) if rest is not None else None
            try:
                public = result_to_public(session_id, result)
            finally:
                try:
                    if pending is not None:
                        self._call(pending.wait)
                    else:
                        self._call(txn.commit, record, state.to_bytes(), ttl)
                except LockLostError as exc:
                    raise SessionBusy(f"{exc}; the frame was not committed, send it again") from exc
            # the service's own stages beside the tracker's; service_pipeline is the wall time of the
            # pipeline, what `dfvo run` spends on the frame; service_admit: arrival → the lock held with
            # the session's options and newest pose (the hop to this thread, the lock's round trip)
            public.timings_ms["service_admit"] = 1e3 * (t_decode - upload.received_at)
            public.timings_ms["service_decode"] = 1e3 * (t_state - t_decode)
            public.timings_ms["service_state_load"] = 1e3 * (t_track - t_state)
            public.timings_ms["service_pipeline"] = 1e3 * (t_done - t_track)
            self._states[session_id] = state
            if state.image_ref_work is not None:
                self._advance_prepared(session_id, result.frame_index, state.image_ref_work)
            # the service's own share: arrival → answer ready, less the pipeline (what a client waits
            # beyond this is the transport)
            now = time.perf_counter()
            public.timings_ms["service_commit"] = 1e3 * (now - t_commit)
            public.timings_ms["service_record"] = 1e3 * (t_commit - t_done)  # the trajectory entry built
            served_ms = 1e3 * (now - upload.received_at)
            public.timings_ms["service_overhead"] = served_ms - public.timings_ms["service_pipeline"]
            return public

    def _advance_prepared(self, session_id: str, index: int, image_work: NDArray[np.uint8]) -> None:
        """Remember the newest prepared frame (a frame measured ahead may already be newer)."""
        current = self._prepared.get(session_id)
        if current is None or index >= current[0]:
            self._prepared[session_id] = (index, image_work)

    # -- inference in worker processes (DFVO_WORKERS > 0)
    def _pool(self, request: SessionCreate) -> InferencePool:
        from models.pool import InferencePool, SourceSpec

        depth_model, flow_model = self._model_files(request)
        depth: tuple[Any, ...] | None = None
        if request.depth is DepthMode.STEREO:
            depth = ("stereo", request.stereo_baseline_m)
        elif request.depth is DepthMode.IMAGE:
            depth = ("files",)
        elif depth_model is not None:
            depth = ("onnx", str(depth_model))
        flow = ("onnx", str(flow_model)) if flow_model else ("dis", DIS_PRESETS[FlowKind(self._dis_name(request))])
        spec = SourceSpec(flow=flow, depth=depth, precision=self.settings.precision)
        if spec not in self._pools:
            self._pools[spec] = InferencePool(spec, self.settings.workers, self.settings.worker_queue)
        return self._pools[spec]

    def prefetch(self, session_id: str, upload: FrameUpload, owner: str | None = None) -> None:
        """Start inference of a frame that will be tracked next (WebSocket lookahead): it runs in a
        worker while the geometry of the previous frame runs here. Best effort: on any problem the
        frame is simply measured when it is processed."""
        if not self.settings.workers:
            return
        try:
            request, _ = self.request_of(session_id, owner)
            previous = self._prepared.get(session_id)
            if previous is None and self.store.last(session_id) is not None:
                return  # history this process has not seen: measure when processing
            if previous is not None and upload.frame_index <= previous[0]:
                return
            vo = self._pipeline(session_id, request)
            prepared = vo.preparer.prepare(self._frame(request, upload))
            ref_index, ref_image = previous if previous is not None else (-1, None)
            future = self._pool(request).submit(session_id, prepared, ref_image)
        except (ServiceError, DfvoError, InferenceError, StoreUnavailableError):
            return
        ahead = self._ahead.setdefault(session_id, {})
        ahead[upload.frame_index] = (ref_index, prepared, future)
        for stale in sorted(ahead)[:-4]:  # a client that never sends what it announced
            ahead.pop(stale)
        self._prepared[session_id] = (upload.frame_index, prepared.image_work)

    def _measure_pooled(self, session_id: str, request: SessionCreate, vo: VisualOdometry, state: OdometryState,
                        frame: Frame) -> Measurement:  # fmt: skip
        vo.check_order(state, frame.index)
        ahead = self._ahead.get(session_id, {}).pop(frame.index, None)
        ref_index = state.tracker.frame_index
        try:
            if ahead is not None and ahead[0] == ref_index:
                _, prepared, future = ahead
            else:
                start = time.perf_counter()
                prepared = vo.preparer.prepare(frame)
                future = self._pool(request).submit(session_id, prepared, state.image_ref_work)
                self.metrics.stage.labels("prepare").observe(time.perf_counter() - start)
            self.metrics.pool_queue.set(sum(p.pending for p in self._pools.values()))
            measured = future.result(timeout=120)
        except PoolBusyError as exc:
            raise SessionBusy(f"inference is saturated: {exc}") from exc
        except InferenceError as exc:
            raise SessionBusy(f"inference failed ({exc}); the frame was not committed, send it again") from exc
        self._advance_prepared(session_id, frame.index, prepared.image_work)
        return vo.measurement(prepared, measured.depth_hw, measured.flow, measured.timings_ms)

    def close(self) -> None:
        for pool in self._pools.values():
            pool.close()
        self._pools.clear()

    def _decode_async(self, upload: FrameUpload) -> Decoding:
        """The decodes of all the upload's parts: those it has started, the others started now."""
        started = upload.decoding or {}
        parts = {"image": upload.image, "right": upload.right, "depth": upload.depth}
        return {part: started[part] if part in started else self.decode(part, data)
                for part, data in parts.items() if data is not None}  # fmt: skip

    def _frame(self, request: SessionCreate, upload: FrameUpload) -> Frame:
        # the decodes run in parallel (OpenCV releases the GIL): PNG inflate is most of the decode time
        decoding = self._decode_async(upload)  # the decodes already started, the others now
        right = None
        depth = None
        if request.depth is DepthMode.STEREO:
            if upload.right is None:
                raise InvalidFrame("this session has depth 'stereo': send the right image as multipart part 'right'")
            image = decoding["image"].result()
            right = decoding["right"].result()
            if right.shape[:2] != image.shape[:2]:
                raise InvalidFrame(
                    f"right image is {right.shape[1]}x{right.shape[0]}, left is {image.shape[1]}x{image.shape[0]}"
                )
        else:
            image = decoding["image"].result()
        if request.depth is DepthMode.IMAGE:
            if upload.depth is None:
                raise InvalidFrame("this session has depth 'image': send the depth image as multipart part 'depth'")
            depth = decoding["depth"].result().astype(np.float32) / request.depth_scale
        cam = request.camera
        if image.shape[:2] != (cam.height, cam.width):
            raise InvalidFrame(
                f"image is {image.shape[1]}x{image.shape[0]}, the session's camera is {cam.width}x{cam.height}"
            )
        return Frame(upload.frame_index, image, upload.timestamp, right, depth)
