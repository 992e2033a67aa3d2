"""Per-session pipelines of this process: the geometry (``VisualOdometry``), where depth and flow are
measured (in the request thread, or in the inference pool ahead of the geometry), and what it keeps
between a session's frames (its last state, frames measured ahead). The store stays the truth: every
cache is checked against the session's newest committed record."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dfvo_core import DfvoConfig, DfvoError, Frame, FrameResult, Intrinsics, Measurement, OdometryState, VisualOdometry
from dfvo_core.sources import DisFlow
from models.contract import ContractError
from models.measure import InThreadMeasurer, Lookahead, Measurer
from models.pool import InferenceError, InferencePool, PoolBusyError
from models.recipe import NetworkCache, SourceRecipe, build_sources, config_for, map_for
from service.api.errors import InferenceUnavailable, InvalidParameters, SessionBusy
from service.api.metrics import ServiceMetrics
from service.api.schemas import SessionCreate
from service.api.settings import Settings
from service.api.store import PoseRecord

__all__ = ["FramePipeline", "SessionOptions"]


@dataclass(frozen=True)
class SessionOptions:
    """A session's options as created (``request``) and the sources they resolve to."""

    request: SessionCreate
    recipe: SourceRecipe


class FramePipeline:
    """``measure`` → ``VisualOdometry.track`` for each session. Where ``Settings.pool_workers`` says so, a
    session's depth and flow come from one inference pool per recipe (its networks only checked here,
    never kept), else from this process (one loaded network per file, shared by the sessions)."""

    def __init__(self, settings: Settings, metrics: ServiceMetrics) -> None:
        self.settings, self.metrics = settings, metrics
        self._networks = NetworkCache(settings.precision)
        self._checked: set[tuple[str, str]] = set()
        self._pools: dict[SourceRecipe, InferencePool] = {}
        self._pipelines: dict[str, tuple[VisualOdometry, Lookahead]] = {}
        self._pooled: set[str] = set()  # sessions whose measurements come from a pool
        # the last state this process committed per session: skips decoding the checkpoint when this
        # process served the previous frame too (valid only while it matches the newest record)
        self._states: dict[str, OdometryState] = {}

    def build(self, session_id: str, options: SessionOptions) -> VisualOdometry:
        """The session's pipeline, built now: camera, tracker options and networks are checked here."""
        request = options.request
        cam = request.camera
        try:
            camera = Intrinsics.from_values([cam.fx, cam.fy, cam.cx, cam.cy, *cam.distortion], cam.width, cam.height)
            config = DfvoConfig().merged({"image": {"width": request.working_width, "height": request.working_height}})
            # a client's tracker options win; a map left at (or set to) auto is decided by the depth
            config = map_for(options.recipe, config_for(options.recipe, config).merged(request.tracker))
            workers = self.settings.pool_workers(bool(options.recipe.networks))
            if workers:  # the workers measure: check the networks once, keep only the geometry here
                for path, kind in options.recipe.networks:
                    if (str(path), kind) not in self._checked:
                        self._networks.load(path, kind)
                        self._checked.add((str(path), kind))
                vo = VisualOdometry(camera, DisFlow(), None, config)  # its sources are never asked
                measurer: Measurer = self._pool(options.recipe, workers)
                self._pooled.add(session_id)
            else:
                depth, flow = build_sources(options.recipe, self._networks)
                vo = VisualOdometry(camera, flow, depth, config)
                measurer = InThreadMeasurer(depth, flow)
        except (DfvoError, ContractError) as exc:
            raise InvalidParameters(f"invalid session options: {exc}") from exc
        except InferenceError as exc:  # not the caller's fault: the workers could not start
            raise InferenceUnavailable(f"the inference workers could not start: {exc}") from exc
        self._pipelines[session_id] = (vo, Lookahead(measurer))
        return vo

    def pipeline(self, session_id: str, options: SessionOptions) -> VisualOdometry:
        built = self._pipelines.get(session_id)
        return built[0] if built is not None else self.build(session_id, options)

    def _pool(self, recipe: SourceRecipe, workers: int) -> InferencePool:
        if recipe not in self._pools:
            self._pools[recipe] = InferencePool(recipe, workers, self.settings.worker_queue)
        return self._pools[recipe]

    def pooled(self, session_id: str) -> bool:
        """Whether the session's depth and flow come from a pool (then frames can be measured ahead)."""
        return session_id in self._pooled

    def state(self, session_id: str, last: PoseRecord | None, load: Callable[[], bytes | None]) -> OdometryState:
        """The state after the session's newest record: this process's own when it committed that record
        (same index and pose: no reset or other replica in between), else the stored checkpoint."""
        cached = self._states.get(session_id)
        if (
            cached is not None
            and last is not None
            and cached.tracker.frame_index == last.frame_index
            and cached.tracker.T_w_ref[:3].ravel().tolist() == last.pose_3x4
        ):
            return cached
        blob = load()
        return OdometryState.from_bytes(blob) if blob else OdometryState()

    def measure(self, session_id: str, options: SessionOptions, state: OdometryState, frame: Frame) -> Measurement:
        """Depth and flow of ``frame`` (measured ahead when it was, against the same reference)."""
        vo, ahead = self._pipelines[session_id]
        vo.check_order(state, frame.index)
        start = time.perf_counter()
        taken = ahead.take(session_id, frame.index, state.tracker.frame_index)
        try:
            if taken is not None:
                prepared, future = taken
                timings = {}
            else:
                prepared = vo.preparer.prepare(frame)
                timings = {"prepare": (time.perf_counter() - start) * 1e3}
                future = ahead.measurer.submit(session_id, prepared, state.image_ref_work)
            if self._pools:
                self.metrics.pool_queue.set(sum(p.pending for p in self._pools.values()))
            measured = future.result(timeout=120)
        except PoolBusyError as exc:
            raise SessionBusy(f"inference is saturated: {exc}") from exc
        except InferenceError as exc:
            raise SessionBusy(f"inference failed ({exc}); the frame was not committed, send it again") from exc
        ahead.advance(session_id, frame.index, prepared.image_work)
        return vo.measurement(prepared, measured.depth_hw, measured.flow, timings | measured.timings_ms)

    def remember(self, session_id: str, state: OdometryState, result: FrameResult) -> None:
        self._states[session_id] = state
        if state.image_ref_work is not None:
            self._pipelines[session_id][1].advance(session_id, result.frame_index, state.image_ref_work)

    def prefetch(self, session_id: str, options: SessionOptions, index: int, frame: Callable[[], Frame],
                 has_history: Callable[[], bool]) -> None:  # fmt: skip
        """Start measuring frame ``index`` (built by ``frame``) that will be tracked next (WebSocket
        look-ahead), in the pool, while the previous frame's geometry runs here; a session with history
        this process has not seen (another replica's) is measured when it is processed."""
        vo = self.pipeline(session_id, options)
        if not self.pooled(session_id):
            return
        ahead = self._pipelines[session_id][1]
        newest = ahead.newest(session_id)
        if (newest is None and has_history()) or (newest is not None and index <= newest[0]):
            return
        ahead.submit(session_id, vo.preparer.prepare(frame()))

    def forget(self, session_id: str) -> None:
        """Drop what this process keeps of a session's history (after a reset or delete)."""
        self._states.pop(session_id, None)
        built = self._pipelines.get(session_id)
        if built is not None:
            built[1].forget(session_id)

    def drop(self, session_id: str) -> None:
        self.forget(session_id)
        self._pipelines.pop(session_id, None)
        self._pooled.discard(session_id)

    def cached_bytes(self, session_id: str) -> int:
        """Bytes of the arrays this process keeps for a session: the checkpoint state, the newest prepared
        frame and frames measured ahead (what one more session costs, allocator aside)."""
        seen: dict[int, int] = {}

        def add(a: object) -> None:
            if isinstance(a, np.ndarray):
                seen[id(a)] = a.nbytes

        state = self._states.get(session_id)
        if state is not None:
            t = state.tracker
            for array in (state.image_ref_work, t.depth_ref_hw, t.mono_depth_ref_hw, t.scale_depth_ref_hw):
                add(array)
        built = self._pipelines.get(session_id)
        if built is not None:
            newest = built[1].newest(session_id)
            add(newest[1] if newest else None)
            for frame in built[1].prepared(session_id):
                for name in ("image_native", "image_work", "right_native", "depth_native_m"):
                    add(getattr(frame, name, None))
        return sum(seen.values())

    def close(self) -> None:
        for pool in self._pools.values():
            pool.close()
        self._pools.clear()
