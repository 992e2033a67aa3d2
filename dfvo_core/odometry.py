"""DF-VO end to end for one camera: prepare the frame, measure depth and flow, track.

``VisualOdometry.process(state, frame)`` is pure in the same sense as :meth:`Tracker.step`; the state
holds the tracker state and the previous working image (what the flow of the next frame needs).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dfvo_core.camera import Intrinsics
from dfvo_core.config import DepthOrigin, DfvoConfig
from dfvo_core.errors import StateError
from dfvo_core.frames import Frame, FramePreparer, PreparedFrame
from dfvo_core.local_map import LocalMap, MapState
from dfvo_core.metric_check import MetricEvidence, fit_ground, judge
from dfvo_core.revisit import KEPT_IMAGE_PREFIX
from dfvo_core.se3 import se3_inverse
from dfvo_core.sources.base import DepthSource, FlowSource
from dfvo_core.state import TrackerState, decode_arrays, encode_arrays
from dfvo_core.tracker import FrameObservation, Tracker
from dfvo_core.tracks import previous_frame_points
from dfvo_core.types import FlowPair, FrameResult, MetricVerdict, StageClock, TrackingState

__all__ = ["Measurement", "OdometryState", "VisualOdometry"]


@dataclass(frozen=True)
class OdometryState:
    tracker: TrackerState = field(default_factory=TrackerState)
    image_ref_work: NDArray[np.uint8] | None = None  # working-size image of the last frame
    metric: MetricEvidence = field(default_factory=MetricEvidence)  # the evidence for the depth's metres
    map: MapState = field(default_factory=MapState)  # the local map (empty unless the map is enabled)

    def _parts(self, kept_apart: bool = False) -> tuple[dict[str, Any], dict[str, NDArray[Any]]]:
        meta, arrays = self.tracker.to_parts()
        if self.image_ref_work is not None:
            arrays = {**arrays, "image_ref_work": self.image_ref_work}
        arrays = {**arrays, **self.map.to_arrays()}
        if kept_apart:
            arrays = {name: a for name, a in arrays.items() if not name.startswith(KEPT_IMAGE_PREFIX)}
        return {"tracker": meta, "ground_heights_m": list(self.metric.heights_m)}, arrays

    def to_bytes(self, kept_apart: bool = False) -> bytes:
        """The whole state; ``kept_apart``: without the local map's kept keyframe images (:meth:`kept_images`,
        which a store writes once each; ``encode_arrays({}, images) + this`` decodes to the whole state)."""
        return encode_arrays(*self._parts(kept_apart))

    def kept_images(self) -> dict[str, NDArray[Any]]:
        """The local map's kept keyframe images by name (``revisit_image_<frame>``): each unchanged as long as
        its keyframe is kept, the bulk of a checkpoint with the map (~0.3 MB each at 640×480)."""
        return {name: a for name, a in self.map.to_arrays().items() if name.startswith(KEPT_IMAGE_PREFIX)}

    def rest_bytes(self, stored: Mapping[str, NDArray[Any]], kept_apart: bool = False) -> bytes | None:
        """This state's encoding less the arrays ``stored`` (a :meth:`Measurement.checkpoint_arrays`
        segment written before it): ``encode_arrays({}, stored) + rest`` decodes to this state. None
        when this state does not hold exactly those arrays (the same objects): encode it whole.
        ``kept_apart``: also less the kept keyframe images (as :meth:`to_bytes`)."""
        meta, arrays = self._parts(kept_apart)
        if any(arrays.get(name) is not value for name, value in stored.items()):
            return None
        return encode_arrays(meta, {name: a for name, a in arrays.items() if name not in stored})

    @classmethod
    def from_bytes(cls, data: bytes) -> OdometryState:
        meta, arrays = decode_arrays(data)
        if "tracker" not in meta:
            raise StateError("odometry state is incomplete: no tracker part")
        image = arrays.pop("image_ref_work", None)
        heights = tuple(float(h) for h in meta.get("ground_heights_m", []))  # absent in older checkpoints
        local_map = MapState.from_arrays(arrays)
        tracker = TrackerState.from_parts(meta["tracker"], arrays)
        return cls(tracker, image, MetricEvidence(heights), local_map)


@dataclass(frozen=True)
class Measurement:
    """What a frame's depth and flow stages measured, before tracking."""

    prepared: PreparedFrame
    depth_work_hw: NDArray[np.float32] | None  # valid metric depth at the working size (0 = invalid)
    flow: FlowPair | None  # previous → this frame and back, at the working size
    timings_ms: dict[str, float]

    def checkpoint_arrays(self) -> dict[str, NDArray[Any]]:
        """The arrays the state after this frame holds (its working image, its metric depth): most of
        the checkpoint's bytes, known before tracking (a service stores them while it tracks; see
        :meth:`OdometryState.rest_bytes`)."""
        arrays: dict[str, NDArray[Any]] = {"image_ref_work": self.prepared.image_work}
        if self.depth_work_hw is not None:
            arrays["depth_ref_hw"] = self.depth_work_hw
        return arrays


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
        m = self.config.map
        network = self.config.metric.origin is DepthOrigin.NETWORK
        sigma, flat = (m.depth_sigma_network, None) if network else (m.depth_sigma_sensor, m.sensor_flat_depth_m)
        self.local_map = LocalMap(self.tracker.K, m, sigma, flat) if m.on else None

    @property
    def camera_work(self) -> Intrinsics:
        return self.preparer.camera_work

    def process(self, state: OdometryState, frame: Frame) -> tuple[OdometryState, FrameResult]:
        """Prepare → measure depth and flow → track, for one frame."""
        return self.track(state, self.measure(state, frame), frame.translation_norm_m)

    def measure(self, state: OdometryState, frame: Frame) -> Measurement:
        """Prepare the frame and measure its depth and its flow from the previous frame."""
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
        return self.measurement(prepared, depth, flow, clock.ms)

    def measurement(
        self,
        prepared: PreparedFrame,
        depth_hw: NDArray[np.floating] | None,
        flow: FlowPair | None,
        timings_ms: dict[str, float] | None = None,
    ) -> Measurement:
        """A frame's depth (at any resolution) and flow measured elsewhere (e.g. in an inference pool,
        possibly ahead of time), ready for :meth:`track`."""
        depth = None if depth_hw is None else self.tracker.valid_depth(self.preparer.depth_to_work(depth_hw))
        return Measurement(prepared, depth, flow, dict(timings_ms or {}))

    def check_order(self, state: OdometryState, index: int) -> None:
        """Raise the tracker's ordering error before any expensive work."""
        self.tracker.check_order(state.tracker, index)

    def track(
        self, state: OdometryState, measured: Measurement, translation_norm_m: float | None = None
    ) -> tuple[OdometryState, FrameResult]:
        """The geometry of one frame from its measurement."""
        p = measured.prepared
        obs = FrameObservation(p.index, p.timestamp, measured.flow, measured.depth_work_hw, translation_norm_m, True)
        tracker_state, result = self.tracker.step(state.tracker, obs)
        clock = StageClock()
        local_map = state.map
        if self.local_map is not None:
            with clock.stage("map"):
                local_map, tracker_state, result = self._map(state, tracker_state, measured, result)
        with clock.stage("metric"):
            evidence, result = self._judge_metres(state.metric, measured, result, translation_norm_m is not None)
        result = replace(result, timings_ms={**measured.timings_ms, **result.timings_ms, **clock.ms})
        return OdometryState(tracker_state, p.image_work, evidence, local_map), result

    def _map(self, state: OdometryState, tracker_state: TrackerState, measured: Measurement,
             result: FrameResult) -> tuple[MapState, TrackerState, FrameResult]:  # fmt: skip
        """The local map after this frame; the tracker chains from the pose it gives."""
        assert self.local_map is not None
        p = measured.prepared
        previous = None  # the previous frame's points, carried into this one by the flow
        depth_prev, cfg = state.tracker.depth_ref_hw, self.config.map
        wanted = cfg.track_on_map and cfg.previous_frame_points > 0 and not state.map.empty
        if wanted and depth_prev is not None and measured.flow is not None:
            previous = previous_frame_points(state.tracker.T_w_ref, depth_prev, measured.flow, self.tracker.K)
        local_map, update = self.local_map.step(state.map, p.index, result.T_w_cur, measured.flow,
                                                measured.depth_work_hw, p.image_work,
                                                result.state is TrackingState.TRACKING,
                                                state.image_ref_work, previous)  # fmt: skip
        T_ref_cur = se3_inverse(state.tracker.T_w_ref) @ update.T_w_cur if state.tracker.started else result.T_ref_cur
        tracker_state = replace(tracker_state, T_w_ref=update.T_w_cur)
        result = replace(result, T_w_cur=update.T_w_cur, T_ref_cur=T_ref_cur, keyframe=update.keyframe,
                         map_points=update.tracked_points, map_bytes=local_map.nbytes,
                         revisions=update.revisions, revisited_keyframe=update.revisited)  # fmt: skip
        return local_map, tracker_state, result

    def _judge_metres(self, evidence: MetricEvidence, measured: Measurement, result: FrameResult,
                      given_lengths: bool) -> tuple[MetricEvidence, FrameResult]:  # fmt: skip
        """The evidence after this frame, and the result with the session's verdict on its metres."""
        cfg = self.config.metric
        fit = None
        depth = measured.depth_work_hw
        if cfg.origin is DepthOrigin.NETWORK and cfg.camera_height_m is not None and depth is not None:
            fit = fit_ground(depth, self.camera_work.K, cfg)
            evidence = evidence.add(fit, cfg.window)
        if given_lengths:  # the caller's lengths (ground truth): metres whatever the depth
            verdict, confidence = MetricVerdict.TRUE, 1.0
        else:
            verdict, confidence = judge(evidence, cfg, depth is not None)
        return evidence, replace(result, metric_verdict=verdict, scale_confidence=round(confidence, 4),
                                 ground_height_m=None if fit is None else round(fit.height_m, 4))  # fmt: skip

    def run(self, frames: Iterable[Frame], state: OdometryState | None = None) -> Iterator[FrameResult]:
        """Track a sequence; yields one result per frame."""
        state = state or OdometryState()
        for frame in frames:
            state, result = self.process(state, frame)
            yield result
