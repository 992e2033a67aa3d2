"""The measurement seam: a prepared frame in, its depth and its flow from the previous frame out, as a
future. :class:`InThreadMeasurer` measures at once in the caller's thread; the inference pool
(:class:`models.pool.InferencePool`) in worker processes, ahead of the geometry. ``dfvo run`` and the
service track whatever a measurer gives them (``VisualOdometry.measurement`` → ``track``)."""

from __future__ import annotations

import threading
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from dfvo_core.frames import PreparedFrame
from dfvo_core.sources.base import DepthSource, FlowSource
from dfvo_core.types import FlowPair, StageClock

__all__ = ["AheadMeasurer", "InThreadMeasurer", "InferenceResult", "Measurer"]


@dataclass(frozen=True)
class InferenceResult:
    depth_hw: NDArray[np.float32] | None  # at the source's resolution (the pipeline resizes it)
    flow: FlowPair | None  # previous → this frame and back, at the working size
    timings_ms: dict[str, float] = field(default_factory=dict)
    worker_pid: int = 0  # 0: measured in this process


class Measurer(Protocol):
    def submit(
        self, stream: str, frame: PreparedFrame, image_ref_work: NDArray[np.uint8] | None, want_depth: bool = True
    ) -> Future[InferenceResult]:
        """Depth of ``frame`` (unless ``want_depth`` is false) and flow from ``image_ref_work`` (none for a
        stream's first frame); ``stream`` names the sequence (a pool keeps a stream's caches together)."""
        ...

    def close(self) -> None: ...


class InThreadMeasurer:
    """Measures in the calling thread, exactly as ``VisualOdometry.measure`` does (same sources, same
    order, same timings' names); the returned future is already done."""

    def __init__(self, depth_source: DepthSource | None, flow_source: FlowSource) -> None:
        self.depth_source, self.flow_source = depth_source, flow_source

    def depth(self, frame: PreparedFrame, want: bool = True) -> tuple[NDArray[np.float32] | None, dict[str, float]]:
        """The frame's depth (None without a depth source or when not wanted) and its timing."""
        clock = StageClock()
        if self.depth_source is None or not want:
            return None, {}
        with clock.stage("depth"):
            depth = self.depth_source.depth(frame)
        return depth, clock.ms

    def flow(
        self, frame: PreparedFrame, image_ref_work: NDArray[np.uint8] | None
    ) -> tuple[FlowPair | None, dict[str, float]]:
        """Flow from the reference image to the frame and back (None for a stream's first frame), timed."""
        clock = StageClock()
        if image_ref_work is None:
            return None, {}
        with clock.stage("flow"):
            flow = self.flow_source.flow_pair(image_ref_work, frame.image_work)
        return flow, clock.ms

    def submit(
        self, stream: str, frame: PreparedFrame, image_ref_work: NDArray[np.uint8] | None, want_depth: bool = True
    ) -> Future[InferenceResult]:
        future: Future[InferenceResult] = Future()
        try:
            (depth, depth_ms), (flow, flow_ms) = self.depth(frame, want_depth), self.flow(frame, image_ref_work)
            future.set_result(InferenceResult(depth, flow, {**depth_ms, **flow_ms}))
        except Exception as exc:  # raised where the result is read, as a pool's failure would be
            future.set_exception(exc)
        return future

    def close(self) -> None:
        pass


class AheadMeasurer:
    """An in-thread measurer's calls on two threads of their own, one for depth and one for flow: depth and
    flow of the next frames run while the caller tracks this one, and beside each other (``dfvo run`` in
    one process; a pool worker runs them the same way). Each source is still called in order from one
    thread, so the results are those of :class:`InThreadMeasurer`, bit for bit. On two cores, the lanes
    made kitti/07 ~1.2x faster end to end than one measuring thread (README, issue 18)."""

    def __init__(self, inner: InThreadMeasurer) -> None:
        self.inner = inner
        self._depth = ThreadPoolExecutor(1, thread_name_prefix="dfvo-depth")
        self._flow = ThreadPoolExecutor(1, thread_name_prefix="dfvo-flow")

    def submit(
        self, stream: str, frame: PreparedFrame, image_ref_work: NDArray[np.uint8] | None, want_depth: bool = True
    ) -> Future[InferenceResult]:
        depth_f = self._depth.submit(self.inner.depth, frame, want_depth)
        flow_f = self._flow.submit(self.inner.flow, frame, image_ref_work)
        out: Future[InferenceResult] = Future()
        lock, finished = threading.Lock(), [0]

        def joined(_: Future[Any]) -> None:
            with lock:  # both lanes may finish at once: the second to finish sets the result
                finished[0] += 1
                if finished[0] < 2:
                    return
            try:
                (depth, depth_ms), (flow, flow_ms) = depth_f.result(), flow_f.result()
                out.set_result(InferenceResult(depth, flow, {**depth_ms, **flow_ms}))
            except BaseException as exc:  # a lane's failure (or its cancelling at close) is the frame's
                out.set_exception(exc)

        depth_f.add_done_callback(joined)
        flow_f.add_done_callback(joined)
        return out

    def close(self) -> None:
        self._depth.shutdown(wait=True, cancel_futures=True)
        self._flow.shutdown(wait=True, cancel_futures=True)


class Lookahead:
    """Measurements submitted ahead of the geometry, per stream: a frame measured against the frame that
    turns out to be its reference is taken when it is tracked; any other is measured when it is needed.
    The one look-ahead of ``dfvo run`` (the next frames of a sequence) and of the service (frames a
    WebSocket client has already sent)."""

    def __init__(self, measurer: Measurer, keep: int = 4) -> None:
        self.measurer, self.keep = measurer, keep
        # per stream: the newest prepared frame (index, working image): the reference of the next one
        self._newest: dict[str, tuple[int, NDArray[np.uint8]]] = {}
        # per stream: frame index → (its reference's index, the prepared frame, its measurement)
        self._ahead: dict[str, dict[int, tuple[int, PreparedFrame, Future[InferenceResult]]]] = {}

    def newest(self, stream: str) -> tuple[int, NDArray[np.uint8]] | None:
        return self._newest.get(stream)

    def advance(self, stream: str, index: int, image_work: NDArray[np.uint8]) -> None:
        """Remember a stream's newest prepared frame (a frame measured ahead may already be newer)."""
        current = self._newest.get(stream)
        if current is None or index >= current[0]:
            self._newest[stream] = (index, image_work)

    def submit(self, stream: str, frame: PreparedFrame) -> None:
        """Measure ``frame`` now against the stream's newest frame, to be tracked later."""
        ref_index, ref_image = self._newest.get(stream, (-1, None))
        future = self.measurer.submit(stream, frame, ref_image)
        ahead = self._ahead.setdefault(stream, {})
        ahead[frame.index] = (ref_index, frame, future)
        for stale in sorted(ahead)[: -self.keep]:  # a client that never sends what it announced
            ahead.pop(stale)
        self._newest[stream] = (frame.index, frame.image_work)

    def take(self, stream: str, index: int, ref_index: int) -> tuple[PreparedFrame, Future[InferenceResult]] | None:
        """The frame's measurement submitted ahead, if it was measured against ``ref_index``."""
        ahead = self._ahead.get(stream, {}).pop(index, None)
        return (ahead[1], ahead[2]) if ahead is not None and ahead[0] == ref_index else None

    def prepared(self, stream: str) -> list[PreparedFrame]:
        """The frames held for a stream (what it costs in memory)."""
        return [frame for _, frame, _ in self._ahead.get(stream, {}).values()]

    def forget(self, stream: str) -> None:
        self._newest.pop(stream, None)
        self._ahead.pop(stream, None)
