"""The DF-VO tracker: one frame of depth and flow in, one pose out (the paper's Algorithm 1).

``Tracker.step`` is a pure function of ``(state, observation)``: the same inputs give the same result
and the new state, which a service can keep outside the process (:class:`TrackerState`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from dfvo_core.camera import Intrinsics
from dfvo_core.choice import Motion, choose_against_rotation, choose_with_essential
from dfvo_core.config import DepthOrigin, DfvoConfig, ModelChoice, TrackingMode
from dfvo_core.correspondences import backward_consistent, check_flow_pair, select_correspondences
from dfvo_core.depth import valid_depth
from dfvo_core.errors import FrameOrderError, InvalidInputError
from dfvo_core.essential import EssentialResult, pose_from_essential
from dfvo_core.pnp import pose_from_pnp
from dfvo_core.rotation import rotation_from_bearings
from dfvo_core.scale import depth_pairs_for_scale, scale_from_depth_ratio
from dfvo_core.scale_filter import carried_depth, scale_through_filter, wide_enough
from dfvo_core.se3 import se3_from_rt
from dfvo_core.state import TrackerState
from dfvo_core.triangulation import depth_from_backward_flow
from dfvo_core.types import (
    Correspondences,
    FlowPair,
    FrameResult,
    ScaleSource,
    StageClock,
    TrackingMethod,
    TrackingState,
)

__all__ = ["FrameObservation", "Tracker"]

F64 = NDArray[np.float64]
# the motions a frame's depth can be triangulated with (not the first frame, no motion, pure rotation, lost)
_MEASURED = (TrackingMethod.ESSENTIAL, TrackingMethod.PNP, TrackingMethod.ESSENTIAL_ROTATION,
             TrackingMethod.ROTATION_DEPTH)  # fmt: skip


@dataclass(frozen=True)
class FrameObservation:
    """Inputs of one frame at the working resolution.

    ``flow`` is ref→cur/cur→ref (None on the first frame); ``depth_hw`` is metric depth of cur (0 or NaN
    = invalid; None = no depth); ``translation_norm_m`` overrides the translation length (``--gt-scale``);
    ``depth_checked``: ``depth_hw`` is already :meth:`Tracker.valid_depth`'s output (kept as it is).
    """

    frame_index: int
    timestamp: float | None = None
    flow: FlowPair | None = None
    depth_hw: NDArray[np.floating] | None = None
    translation_norm_m: float | None = None
    depth_checked: bool = False


class Tracker:
    """Frame-to-frame DF-VO tracking for one camera at the working resolution."""

    def __init__(self, camera: Intrinsics, config: DfvoConfig | None = None) -> None:
        if camera.is_distorted:
            raise InvalidInputError("the tracker needs undistorted working-resolution intrinsics")
        self.camera = camera
        self.config = config or DfvoConfig()
        self.K = camera.K

    def valid_depth(self, depth_hw: NDArray[np.floating]) -> NDArray[np.float32]:
        """Depth as the tracker uses and keeps it: 0 outside the configured crop and range."""
        return valid_depth(depth_hw, self.config.depth)

    def step(self, state: TrackerState, obs: FrameObservation) -> tuple[TrackerState, FrameResult]:
        self._check(state, obs)
        clock = StageClock()
        counts: dict[str, int | float | None] = {}
        depth = obs.depth_hw if obs.depth_checked or obs.depth_hw is None else self.valid_depth(obs.depth_hw)
        if not state.started:
            motion = Motion(np.eye(4), TrackingMethod.INITIAL, None, ScaleSource.NONE)
            return self._finish(state, obs, depth, motion, counts, clock)
        assert obs.flow is not None
        # Select correspondences
        with clock.stage("select"):
            selection = select_correspondences(obs.flow, self.config.keypoints, validate=False)  # _check did
        corr = selection.correspondences
        counts["num_correspondences"] = len(corr)
        if selection.failure is not None:
            motion = self._constant_motion(state, selection.failure)
        else:
            median = float(np.median(np.linalg.norm(corr.kp_cur_n2 - corr.kp_ref_n2, axis=1)))
            counts["median_flow_px"] = median
            if median < self.config.tracking.no_motion_flow_px:
                reason = f"median flow {median:.3f} px"
                motion = Motion(np.eye(4), TrackingMethod.NO_MOTION, None, ScaleSource.NONE, reason)
            else:
                # Essential matrix with GRIC → scale from depth → PnP fallback → pure rotation
                motion = self._with_hint(self._track(state, obs, corr, depth, clock, counts), obs, state)
        return self._finish(state, obs, depth, motion, counts, clock, corr)

    def _track(
        self,
        state: TrackerState,
        obs: FrameObservation,
        corr: Correspondences,
        depth: NDArray[np.float32] | None,
        clock: StageClock,
        counts: dict[str, int | float | None],
    ) -> Motion:
        mode = self.config.tracking.mode
        rng = np.random.default_rng([self.config.seed, obs.frame_index])
        # OpenCV's RANSAC samplers draw from a per-thread RNG: seed it per frame so that results do not
        # depend on which thread (or process, or replica) runs the frame, nor on what ran there before
        cv2.setRNGSeed(int(rng.integers(0, 2**31 - 1)))
        ess: EssentialResult | None = None
        reason: str | None = None
        if mode is not TrackingMode.PNP:
            metric_pnp = mode is not TrackingMode.ESSENTIAL and state.depth_ref_hw is not None
            with clock.stage("essential"):
                ess = pose_from_essential(corr, self.K, self.config.essential, rng,
                                          self.config.metric.origin if metric_pnp else None)  # fmt: skip
            counts.update(num_essential_inliers=ess.num_inliers, num_cheirality=ess.num_cheirality,
                          gric_e=ess.gric_e, gric_h=ess.gric_h)  # fmt: skip
            if ess.evidence is not None:
                counts.update(t_sigma_deg=ess.evidence.t_sigma_deg, parallax_px=ess.evidence.parallax_px)
            reason = ess.failure
            if ess.failure is None:
                with clock.stage("scale"):
                    scaled, reason = self._scaled_essential(ess, corr, depth, obs, state, counts)
                if not self._competes(state, obs):
                    if scaled is not None:
                        return scaled
                else:
                    candidate = scaled or self._with_previous_scale(ess, state, reason)
                    if candidate is not None:
                        depth_ref = state.reference_depth_hw
                        assert depth_ref is not None
                        return choose_with_essential(candidate, ess, corr, depth_ref, depth, self.K, self.config,
                                                     self._pnp_source(state), rng, clock, counts)  # fmt: skip
        depth_ref = state.reference_depth_hw
        if mode is not TrackingMode.ESSENTIAL and depth_ref is not None:
            with clock.stage("pnp"):
                pnp = pose_from_pnp(corr, depth_ref, self.K, self.config.pnp, rng)
            counts["num_pnp_inliers"] = pnp.num_inliers
            if pnp.T_ref_cur is not None:
                motion = Motion(pnp.T_ref_cur, TrackingMethod.PNP, None, self._pnp_source(state), reason)
                if ess is None or not self._competes(state, obs):
                    return motion
                return choose_against_rotation(motion, corr, depth_ref, depth, self.K, self.config, rng, clock, counts)
            reason = f"{reason}; {pnp.failure}" if reason else pnp.failure
        if ess is not None and ess.R_ref_cur is not None and ess.t_ref_cur is not None:
            # E without a scale of its own: keep the previous one
            source = ScaleSource.PREVIOUS if state.scale else ScaleSource.UNKNOWN
            T = se3_from_rt(ess.R_ref_cur, (state.scale or 1.0) * ess.t_ref_cur)
            return Motion(T, TrackingMethod.ESSENTIAL, state.scale, source, reason)
        if self.config.tracking.rotation_fallback:
            with clock.stage("rotation"):
                rot = rotation_from_bearings(corr, self.K, self.config.pnp.reprojection_px, rng)
            if rot.R_ref_cur is not None:
                T = se3_from_rt(rot.R_ref_cur, np.zeros(3))
                return Motion(T, TrackingMethod.ROTATION_ONLY, None, ScaleSource.NONE, reason)
        return self._constant_motion(state, reason or "no tracker succeeded")

    def _competes(self, state: TrackerState, obs: FrameObservation) -> bool:
        """Whether E+scale competes with PnP (auto mode, evidence choice, a depth of the reference frame:
        metric, or monocular triangulated) rather than PnP being only its fallback."""
        t = self.config.tracking
        return (
            t.mode is TrackingMode.HYBRID
            and t.choice is ModelChoice.EVIDENCE
            and (state.depth_ref_hw is not None or state.mono_depth_ref_hw is not None)
            and obs.translation_norm_m is None
        )

    @staticmethod
    def _pnp_source(state: TrackerState) -> ScaleSource:
        return ScaleSource.PNP if state.depth_ref_hw is not None else ScaleSource.RELATIVE

    @staticmethod
    def _with_previous_scale(ess: EssentialResult, state: TrackerState, reason: str | None) -> Motion | None:
        """E whose scale failed this frame, at the previous frame's scale (None without one)."""
        if state.scale is None or ess.R_ref_cur is None or ess.t_ref_cur is None:
            return None
        T = se3_from_rt(ess.R_ref_cur, state.scale * ess.t_ref_cur)
        return Motion(T, TrackingMethod.ESSENTIAL, state.scale, ScaleSource.PREVIOUS, reason)

    @staticmethod
    def _constant_motion(state: TrackerState, reason: str) -> Motion:
        return Motion(state.T_ref_prev, TrackingMethod.CONSTANT_MOTION, state.scale, ScaleSource.PREVIOUS, reason)

    def _scaled_essential(
        self,
        ess: EssentialResult,
        corr: Correspondences,
        depth: NDArray[np.float32] | None,
        obs: FrameObservation,
        state: TrackerState,
        counts: dict[str, int | float | None],
    ) -> tuple[Motion | None, str | None]:
        """E with a scale: ground truth, cur depth, or (monocular) the last frame's triangulated depth.

        None means "let PnP try": metric depth exists but gave no scale this frame.
        """
        assert ess.R_ref_cur is not None and ess.t_ref_cur is not None
        R, t = ess.R_ref_cur, ess.t_ref_cur
        if obs.translation_norm_m is not None:
            T = se3_from_rt(R, t)
            return Motion(T, TrackingMethod.ESSENTIAL, obs.translation_norm_m, ScaleSource.GROUND_TRUTH), None
        if depth is None and state.depth_ref_hw is not None:
            return None, "no depth for this frame"
        if depth is None and state.mono_depth_ref_hw is None:
            # monocular and nothing triangulated yet: this translation defines the unit
            return Motion(se3_from_rt(R, t), TrackingMethod.ESSENTIAL, 1.0, ScaleSource.UNKNOWN), None
        inliers = corr.subset(ess.inlier_mask_n)
        if depth is not None:
            z_tri, z_depth = depth_pairs_for_scale(inliers, R, t, self.K, depth)
        else:
            assert state.mono_depth_ref_hw is not None
            z_tri, z_depth = depth_pairs_for_scale(inliers, R, t, self.K, state.mono_depth_ref_hw, in_ref=True)
        rng = np.random.default_rng([self.config.seed, obs.frame_index, 1])
        sc = scale_from_depth_ratio(z_tri, z_depth, self.config.scale, rng)
        counts["num_scale_inliers"] = sc.num_inliers
        if sc.scale is None:
            return None, sc.failure
        if depth is None:
            return Motion(se3_from_rt(R, sc.scale * t), TrackingMethod.ESSENTIAL, sc.scale, ScaleSource.RELATIVE), None
        scale, log_var = self._filtered_scale(sc.scale, inliers, R, t, state, counts)
        motion = Motion(se3_from_rt(R, scale * t), TrackingMethod.ESSENTIAL, scale, ScaleSource.DEPTH,
                        scale_log_var=log_var)  # fmt: skip
        return motion, None

    @property
    def filters_scale(self) -> bool:
        """Whether a depth network's scale is filtered with the one the last frame's triangulation carries."""
        return self.config.scale.relative_sigma > 0.0 and self.config.metric.origin is DepthOrigin.NETWORK

    def _filtered_scale(self, scale_network: float, inliers: Correspondences, R: F64, t: F64, state: TrackerState,
                        counts: dict[str, int | float | None]) -> tuple[float, float | None]:  # fmt: skip
        """(scale, variance of its log): the network's alone, or through the scale filter (dfvo_core.scale_filter)."""
        if not self.filters_scale:
            return scale_network, None
        filtered = scale_through_filter(scale_network, inliers, R, t, self.K, self._scale_depth_of(state),
                                        state.scale_log_var, self.config.scale)  # fmt: skip
        counts.update(scale_network=scale_network, scale_relative=filtered.relative)
        return filtered.scale, filtered.log_var

    @staticmethod
    def _with_hint(motion: Motion, obs: FrameObservation, state: TrackerState) -> Motion:
        """Apply a caller-given translation length (``--gt-scale``) to any measured motion."""
        norm = obs.translation_norm_m
        if norm is None or motion.method is TrackingMethod.CONSTANT_MOTION:
            return motion
        T = motion.T_ref_cur.copy()
        t = T[:3, 3]
        direction = t / np.linalg.norm(t) if np.linalg.norm(t) > 1e-12 else state.t_direction
        T[:3, 3] = norm * direction
        return replace(motion, T_ref_cur=T, scale=norm, scale_source=ScaleSource.GROUND_TRUTH)

    def _finish(
        self,
        state: TrackerState,
        obs: FrameObservation,
        depth: NDArray[np.float32] | None,
        motion: Motion,
        counts: dict[str, int | float | None],
        clock: StageClock,
        corr: Correspondences | None = None,
    ) -> tuple[TrackerState, FrameResult]:
        # Update the pose: T_w_cur = T_w_ref · T_ref_cur
        T_w_cur = state.T_w_ref @ motion.T_ref_cur
        t = motion.T_ref_cur[:3, 3]
        norm = float(np.linalg.norm(t))
        new_state = TrackerState(
            frame_index=obs.frame_index,
            timestamp=obs.timestamp,
            T_w_ref=T_w_cur,
            T_ref_prev=motion.T_ref_cur,
            t_direction=t / norm if norm > 1e-12 else state.t_direction,
            scale=motion.scale if motion.scale is not None else state.scale,
            scale_log_var=self._scale_log_var(state, motion),
            depth_ref_hw=depth,
            mono_depth_ref_hw=self._mono_depth(state, obs, depth, motion, clock),
            scale_depth_ref_hw=self._scale_depth(state, obs, depth, motion, clock, corr),
        )
        status = {
            TrackingMethod.INITIAL: TrackingState.INITIALISING,
            TrackingMethod.CONSTANT_MOTION: TrackingState.LOST,
        }.get(motion.method, TrackingState.TRACKING)
        reason = _explain(motion, counts)
        result = FrameResult(
            frame_index=obs.frame_index,
            timestamp=obs.timestamp,
            T_w_cur=T_w_cur,
            T_ref_cur=motion.T_ref_cur,
            method=motion.method,
            state=status,
            scale=motion.scale,
            scale_source=motion.scale_source,
            reason=reason,
            timings_ms=dict(clock.ms),
            correspondences=corr,
            **{k: v for k, v in counts.items() if v is not None},  # type: ignore[arg-type]
        )
        return new_state, result

    def _scale_depth_of(self, state: TrackerState) -> NDArray[np.float16] | None:
        """The state's depth for the filter, if it is of this camera and stride (a resumed checkpoint may not be)."""
        depth, stride = state.scale_depth_ref_hw, self.config.scale.relative_depth_stride
        shape = (-(-self.camera.height // stride), -(-self.camera.width // stride))
        return depth if depth is not None and depth.shape == shape else None

    def _scale_log_var(self, state: TrackerState, motion: Motion) -> float | None:
        """The scale filter's variance after this frame: its own; the last one where the camera stood still; else
        a network's metres alone (None: the next frame starts the filter afresh)."""
        if motion.scale_log_var is not None or not self.filters_scale:
            return motion.scale_log_var
        if motion.method is TrackingMethod.NO_MOTION:
            return state.scale_log_var
        return self.config.scale.network_sigma**2 if motion.scale_source.in_units else None

    def _scale_depth(self, state: TrackerState, obs: FrameObservation, depth: NDArray[np.float32] | None,
                     motion: Motion, clock: StageClock,
                     corr: Correspondences | None) -> NDArray[np.float16] | None:  # fmt: skip
        """For the scale filter, this frame's depth triangulated from its flow (dfvo_core.scale_filter), where the
        next frame can use it: E may track it (not in PnP mode), this frame's correspondences had the parallax."""
        if not self.filters_scale or depth is None or obs.flow is None:
            return None
        if motion.method is TrackingMethod.NO_MOTION:
            return state.scale_depth_ref_hw  # same viewpoint, same depth
        if (motion.method not in _MEASURED or not motion.scale_source.in_units or corr is None
                or self.config.tracking.mode is TrackingMode.PNP
                or not wide_enough(corr, motion.T_ref_cur[:3, :3], self.K, self.config.scale)):  # fmt: skip
            return None
        with clock.stage("scale_depth"):
            cfg = self.config.scale
            consistent = backward_consistent(obs.flow, self.config.keypoints.fb_threshold_px, cfg.relative_depth_stride)
            return carried_depth(obs.flow.backward_hw2, consistent, self.K, motion.T_ref_cur, cfg)

    def _mono_depth(
        self,
        state: TrackerState,
        obs: FrameObservation,
        depth: NDArray[np.float32] | None,
        motion: Motion,
        clock: StageClock,
    ) -> NDArray[np.float32] | None:
        """Without metric depth, triangulate this frame's depth so the next frame keeps the scale."""
        if depth is not None or state.depth_ref_hw is not None or obs.flow is None:
            return None
        if motion.method is TrackingMethod.NO_MOTION:
            return state.mono_depth_ref_hw  # same viewpoint, same depth
        if motion.method not in _MEASURED or not motion.scale_source.in_units:
            return None
        with clock.stage("mono_depth"):
            consistent = backward_consistent(obs.flow, self.config.keypoints.fb_threshold_px)
            return depth_from_backward_flow(obs.flow.backward_hw2, consistent, self.K, motion.T_ref_cur)

    @staticmethod
    def check_order(state: TrackerState, frame_index: int) -> None:
        """FrameOrderError unless ``frame_index`` follows the state's frame."""
        if frame_index <= state.frame_index:
            raise FrameOrderError(f"frame {frame_index} does not follow frame {state.frame_index}")

    def _check(self, state: TrackerState, obs: FrameObservation) -> None:
        self.check_order(state, obs.frame_index)
        size = (self.camera.height, self.camera.width)
        if state.started:
            if obs.flow is None:
                raise InvalidInputError("flow is required for every frame after the first")
            if check_flow_pair(obs.flow) != size:
                raise InvalidInputError(f"flow is {obs.flow.forward_hw2.shape[:2]}, working size is {size}")
        if obs.depth_hw is not None and obs.depth_hw.shape != size:
            raise InvalidInputError(f"depth is {obs.depth_hw.shape}, working size is {size}")
        if obs.translation_norm_m is not None and not (
            np.isfinite(obs.translation_norm_m) and obs.translation_norm_m >= 0
        ):
            raise InvalidInputError("translation_norm_m must be a finite non-negative number")


def _explain(motion: Motion, counts: dict[str, int | float | None]) -> str:
    """Why this frame's model gave the pose, as ``"<method>: <evidence>"`` (every frame has one)."""
    why = motion.reason
    if why is None and motion.method is TrackingMethod.INITIAL:
        why = "first frame"
    elif why is None and motion.method is TrackingMethod.ESSENTIAL:
        ge, gh, sigma = counts.get("gric_e"), counts.get("gric_h"), counts.get("t_sigma_deg")
        why = "GRIC prefers E" if ge is None or gh is None else f"GRIC E {ge:.0f} < H {gh:.0f}"
        if sigma is not None:
            why += f", direction ±{sigma:.2f}°"
    prefix = f"{motion.method}: "
    why = why or "measured"
    return why if why.startswith(prefix) else prefix + why
