"""DF-VO end to end for one camera: prepare the frame, measure depth and flow, track.

``VisualOdometry.process(state, frame)`` is pure in the same sense as :meth:`Tracker.step`; the state
holds the tracker state and the previous working image (what the flow of the next frame needs).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from dfvo_core.camera import Intrinsics
from dfvo_core.config import DfvoConfig
from dfvo_core.errors import StateError
from dfvo_core.frames import Frame, FramePreparer, PreparedFrame
from dfvo_core.sources.base import DepthSource, FlowSource
from dfvo_core.state import TrackerState, decode_arrays, encode_arrays
from dfvo_core.tracker import FrameObservation, Tracker
from dfvo_core.types import FlowPair, FrameResult, StageClock

__all__ = ["OdometryState", "VisualOdometry"]


@dataclass(frozen=True)
class OdometryState:
    tracker: TrackerState = field(default_factory=TrackerState)
    image_ref_work: NDArray[np.uint8] | None = None  # working-size image of the last frame

    def to_bytes(self) -> bytes:
        meta, arrays = self.tracker.to_parts()
        if self.image_ref_work is not None:
            arrays = {**arrays, "image_ref_work": self.image_ref_work}
        return encode_arrays({"tracker": meta}, arrays)

    @classmethod
    def from_bytes(cls, data: bytes) -> OdometryState:
        meta, arrays = decode_arrays(data)
        if "tracker" not in meta:
            raise StateError("odometry state is incomplete: no tracker part")
        image = arrays.pop("image_ref_work", None)
        return cls(TrackerState.from_parts(meta["tracker"], arrays), image)


class VisualOdometry:
    """Composes frame preparation, a depth source (optional), a flow source and the tracker."""

    def __init__(
        self,
        camera: Intrinsics,
        flow_source: FlowSource,
        depth_source: DepthSource | None = None,
        config: DfvoConfig | None = None,
    ) -> None:
        self.config = config or DfvoConfig()
        self.preparer = FramePreparer(camera, self.config.image.working_size(camera.width, camera.height))
        self.tracker = Tracker(self.preparer.camera_work, self.config)
        self.flow_source = flow_source
        self.depth_source = depth_source

    @property
    def camera_work(self) -> Intrinsics:
        return self.preparer.camera_work

    def process(self, state: OdometryState, frame: Frame) -> tuple[OdometryState, FrameResult]:
        """Prepare → measure depth and flow → track, for one frame."""
        self.check_order(state, frame.index)
        clock = StageClock()
        with clock.stage("prepare"):
            prepared = self.preparer.prepare(frame)
        depth = None
        if self.depth_source is not None:
            with clock.stage("depth"):
                depth = self.depth_source.depth(prepared)
        flow = None
        if state.image_ref_work is not None:
            with clock.stage("flow"):
                flow = self.flow_source.flow_pair(state.image_ref_work, prepared.image_work)
        return self.track(state, prepared, depth, flow, frame.translation_norm_m, clock.ms)

    def check_order(self, state: OdometryState, index: int) -> None:
        """Raise the tracker's ordering error before any expensive work."""
        if index <= state.tracker.frame_index:
            self.tracker.step(state.tracker, FrameObservation(index))

    def track(
        self,
        state: OdometryState,
        prepared: PreparedFrame,
        depth_hw: NDArray[np.floating] | None,
        flow: FlowPair | None,
        translation_norm_m: float | None = None,
        timings_ms: dict[str, float] | None = None,
    ) -> tuple[OdometryState, FrameResult]:
        """The geometry of one frame, from depth (at any resolution) and flow measured elsewhere
        (e.g. in an inference pool, possibly ahead of time)."""
        depth = None if depth_hw is None else self.preparer.depth_to_work(depth_hw)
        obs = FrameObservation(prepared.index, prepared.timestamp, flow, depth, translation_norm_m)
        tracker_state, result = self.tracker.step(state.tracker, obs)
        result = replace(result, timings_ms={**(timings_ms or {}), **result.timings_ms})
        return OdometryState(tracker_state, prepared.image_work), result

    def run(self, frames: Iterable[Frame], state: OdometryState | None = None) -> Iterator[FrameResult]:
        """Track a sequence; yields one result per frame."""
        state = state or OdometryState()
        for frame in frames:
            state, result = self.process(state, frame)
            yield result
