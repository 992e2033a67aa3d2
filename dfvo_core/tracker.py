"""The DF-VO tracker: one frame of depth and flow in, one pose out (the paper's Algorithm 1).

``Tracker.step`` is a pure function of ``(state, observation)``: the same inputs give the same result
and the new state, which a service can keep outside the process (:class:`TrackerState`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from dfvo_core.camera import Intrinsics
from dfvo_core.config import DfvoConfig, TrackingMode
from dfvo_core.correspondences import check_flow_pair, select_correspondences
from dfvo_core.depth import valid_depth
from dfvo_core.errors import FrameOrderError, InvalidInputError
from dfvo_core.essential import EssentialResult, pose_from_essential
from dfvo_core.pnp import pose_from_pnp
from dfvo_core.rotation import rotation_from_bearings
from dfvo_core.scale import depth_pairs_for_scale, scale_from_depth_ratio
from dfvo_core.se3 import se3_from_rt
from dfvo_core.state import TrackerState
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


@dataclass(frozen=True)
class FrameObservation:
    """Inputs of one frame at the working resolution.

    ``flow`` is ref→cur/cur→ref (None on the first frame); ``depth_hw`` is metric depth of cur (0 or NaN
    = invalid; None = no depth); ``translation_norm_m`` overrides the translation length (``--gt-scale``).
    """

    frame_index: int
    timestamp: float | None = None
    flow: FlowPair | None = None
    depth_hw: NDArray[np.floating] | None = None
    translation_norm_m: float | None = None


@dataclass(frozen=True)
class _Motion:
    T_ref_cur: F64
    method: TrackingMethod
    scale: float | None
    scale_source: ScaleSource
    reason: str | None = None


class Tracker:
    """Frame-to-frame DF-VO tracking for one camera at the working resolution."""

    def __init__(self, camera: Intrinsics, config: DfvoConfig | None = None) -> None:
        if camera.is_distorted:
            raise InvalidInputError("the tracker needs undistorted working-resolution intrinsics")
        self.camera = camera
        self.config = config or DfvoConfig()
        self.K = camera.K

    def step(self, state: TrackerState, obs: FrameObservation) -> tuple[TrackerState, FrameResult]:
        self._check(state, obs)
        clock = StageClock()
        depth = None if obs.depth_hw is None else valid_depth(obs.depth_hw, self.config.depth)
        if not state.started:
            return self._finish(
                state,
                obs,
                depth,
                _Motion(np.eye(4), TrackingMethod.INITIAL, None, ScaleSource.NONE),
                {},
                clock,
            )
        assert obs.flow is not None
        rng = np.random.default_rng([self.config.seed, obs.frame_index])
        counts: dict[str, int | float | None] = {}
        # Select correspondences
        with clock.stage("select"):
            selection = select_correspondences(obs.flow, self.config.keypoints)
        corr = selection.correspondences
        counts["num_correspondences"] = len(corr)
        if selection.failure is not None:
            motion = _Motion(
                state.T_ref_prev,
                TrackingMethod.CONSTANT_MOTION,
                state.scale,
                ScaleSource.PREVIOUS,
                selection.failure,
            )
            return self._finish(state, obs, depth, motion, counts, clock)
        median_flow = float(np.median(np.linalg.norm(corr.kp_cur_n2 - corr.kp_ref_n2, axis=1)))
        counts["median_flow_px"] = median_flow
        if median_flow < self.config.tracking.no_motion_flow_px:
            motion = _Motion(
                np.eye(4),
                TrackingMethod.NO_MOTION,
                None,
                ScaleSource.NONE,
                f"median flow {median_flow:.3f} px",
            )
            return self._finish(state, obs, depth, motion, counts, clock)
        # Essential matrix with model selection, then scale from depth
        found: _Motion | None = None
        unscaled: _Motion | None = None
        reason: str | None = None
        if self.config.tracking.mode is not TrackingMode.PNP:
            with clock.stage("essential"):
                pnp_possible = (
                    self.config.tracking.mode is not TrackingMode.ESSENTIAL and state.depth_ref_hw is not None
                )
                ess = pose_from_essential(corr, self.K, self.config.essential, rng, pnp_possible)
            counts.update(
                num_essential_inliers=ess.num_inliers,
                num_cheirality=ess.num_cheirality,
                gric_e=ess.gric_e,
                gric_h=ess.gric_h,
            )
            reason = ess.failure
            if ess.failure is None:
                assert ess.R_ref_cur is not None and ess.t_ref_cur is not None
                with clock.stage("scale"):
                    found, reason = self._scaled_essential(ess, corr, depth, obs, state, counts)
                unscaled = _Motion(
                    se3_from_rt(ess.R_ref_cur, (state.scale or 1.0) * ess.t_ref_cur),
                    TrackingMethod.ESSENTIAL,
                    state.scale,
                    ScaleSource.PREVIOUS if state.scale else ScaleSource.UNKNOWN,
                    reason,
                )
        # PnP on the reference depth
        if (
            (found is None or found.scale_source is ScaleSource.UNKNOWN)
            and self.config.tracking.mode is not TrackingMode.ESSENTIAL
            and state.depth_ref_hw is not None
        ):
            with clock.stage("pnp"):
                pnp = pose_from_pnp(corr, state.depth_ref_hw, self.K, self.config.pnp, rng)
            counts["num_pnp_inliers"] = pnp.num_inliers
            if pnp.T_ref_cur is not None:
                found = _Motion(pnp.T_ref_cur, TrackingMethod.PNP, None, ScaleSource.PNP, reason)
            else:
                reason = f"{reason}; {pnp.failure}" if reason else pnp.failure
        if found is None and unscaled is not None:
            found = unscaled
        # Pure rotation when E is rejected and nothing metric is available
        if found is None and self.config.tracking.rotation_fallback:
            with clock.stage("rotation"):
                rot = rotation_from_bearings(corr, self.K, self.config.pnp.reprojection_px, rng)
            if rot.R_ref_cur is not None:
                found = _Motion(
                    se3_from_rt(rot.R_ref_cur, np.zeros(3)),
                    TrackingMethod.ROTATION_ONLY,
                    None,
                    ScaleSource.NONE,
                    reason,
                )
        if found is None:
            found = _Motion(state.T_ref_prev, TrackingMethod.CONSTANT_MOTION, state.scale, ScaleSource.PREVIOUS, reason)
        return self._finish(state, obs, depth, self._with_hint(found, obs, state), counts, clock)

    def _scaled_essential(
        self,
        ess: EssentialResult,
        corr: Correspondences,
        depth: NDArray[np.float32] | None,
        obs: FrameObservation,
        state: TrackerState,
        counts: dict[str, int | float | None],
    ) -> tuple[_Motion | None, str | None]:
        assert ess.R_ref_cur is not None and ess.t_ref_cur is not None
        R, t = ess.R_ref_cur, ess.t_ref_cur
        if obs.translation_norm_m is not None:
            return _Motion(
                se3_from_rt(R, t), TrackingMethod.ESSENTIAL, obs.translation_norm_m, ScaleSource.GROUND_TRUTH
            ), None
        if depth is None:
            if state.depth_ref_hw is not None:
                return None, "no depth for this frame"
            return _Motion(se3_from_rt(R, t), TrackingMethod.ESSENTIAL, None, ScaleSource.UNKNOWN), None
        z_tri, z_depth = depth_pairs_for_scale(corr.subset(ess.inlier_mask_n), R, t, self.K, depth)
        sc = scale_from_depth_ratio(
            z_tri, z_depth, self.config.scale, np.random.default_rng([self.config.seed, obs.frame_index, 1])
        )
        counts["num_scale_inliers"] = sc.num_inliers
        if sc.scale is None:
            return None, sc.failure
        return _Motion(se3_from_rt(R, sc.scale * t), TrackingMethod.ESSENTIAL, sc.scale, ScaleSource.DEPTH), None

    @staticmethod
    def _with_hint(motion: _Motion, obs: FrameObservation, state: TrackerState) -> _Motion:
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
        motion: _Motion,
        counts: dict[str, int | float | None],
        clock: StageClock,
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
            depth_ref_hw=depth,
        )
        status = {
            TrackingMethod.INITIAL: TrackingState.INITIALISING,
            TrackingMethod.CONSTANT_MOTION: TrackingState.LOST,
        }.get(motion.method, TrackingState.TRACKING)
        result = FrameResult(
            frame_index=obs.frame_index,
            timestamp=obs.timestamp,
            T_w_cur=T_w_cur,
            T_ref_cur=motion.T_ref_cur,
            method=motion.method,
            state=status,
            scale=motion.scale,
            scale_source=motion.scale_source,
            reason=motion.reason,
            timings_ms=dict(clock.ms),
            **{k: v for k, v in counts.items() if v is not None},  # type: ignore[arg-type]
        )
        return new_state, result

    def _check(self, state: TrackerState, obs: FrameObservation) -> None:
        if obs.frame_index <= state.frame_index:
            raise FrameOrderError(f"frame {obs.frame_index} does not follow frame {state.frame_index}")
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
