import cv2
import numpy as np
import pytest

from dfvo_core import (
    DfvoConfig,
    FlowPair,
    FrameObservation,
    FrameOrderError,
    InvalidInputError,
    ScaleSource,
    StateError,
    Tracker,
    TrackerState,
    TrackingMethod,
    TrackingState,
)
from dfvo_core.se3 import relative_se3, se3_from_rt, so3_angle_deg
from dfvo_core.synthetic import exact_flow_pair, flow_from_depth
from tests.conftest import CAMERA, SyntheticSequence


def run(street: SyntheticSequence, tracker: Tracker, depth: bool = True, hint: bool = False) -> list:
    state, results = TrackerState(), []
    for k in range(len(street.poses)):
        obs = FrameObservation(
            k,
            float(k),
            None if k == 0 else street.flow(k),
            street.depths[k] if depth else None,
            float(np.linalg.norm(street.T_ref_cur(k)[:3, 3])) if hint and k else None,
        )
        state, r = tracker.step(state, obs)
        results.append(r)
    return results


def test_multi_frame_trajectory_is_recovered_exactly(street: SyntheticSequence) -> None:
    """E + scale on exact flow and depth (PnP only as its fallback, as the reference runs)."""
    results = run(street, Tracker(CAMERA, DfvoConfig().merged({"tracking": {"choice": "fallback"}})))
    assert results[0].method is TrackingMethod.INITIAL and results[0].state is TrackingState.INITIALISING
    T0 = street.poses[0]
    for r, T in zip(results[1:], street.poses[1:], strict=True):
        assert r.method is TrackingMethod.ESSENTIAL and r.scale_source is ScaleSource.DEPTH and r.metric
        expected = relative_se3(T0, T)
        assert np.linalg.norm(r.T_w_cur[:3, 3] - expected[:3, 3]) < 1e-5
        assert so3_angle_deg(relative_se3(expected, r.T_w_cur)) < 1e-4
        assert r.num_correspondences > 1500 and r.num_scale_inliers > 100
        assert {"select", "essential", "scale"} <= set(r.timings_ms)


def test_pnp_mode_and_gt_scale_hint(street: SyntheticSequence) -> None:
    from dfvo_core import DfvoConfig

    results = run(street, Tracker(CAMERA, DfvoConfig().merged({"tracking": {"mode": "pnp"}})))
    assert all(r.method is TrackingMethod.PNP for r in results[1:])
    assert np.linalg.norm(results[-1].T_w_cur[:3, 3] - relative_se3(street.poses[0], street.poses[-1])[:3, 3]) < 1e-4
    hinted = run(street, Tracker(CAMERA), depth=False, hint=True)
    assert all(r.scale_source is ScaleSource.GROUND_TRUTH for r in hinted[1:])
    assert np.linalg.norm(hinted[-1].T_w_cur[:3, 3] - relative_se3(street.poses[0], street.poses[-1])[:3, 3]) < 1e-4


def test_without_depth_the_scale_is_relative_and_consistent(street: SyntheticSequence) -> None:
    results = run(street, Tracker(CAMERA), depth=False)
    first = results[1]
    assert first.method is TrackingMethod.ESSENTIAL and first.scale_source is ScaleSource.UNKNOWN
    assert np.linalg.norm(first.T_ref_cur[:3, 3]) == pytest.approx(1.0) and not first.metric
    unit = np.linalg.norm(street.T_ref_cur(1)[:3, 3])  # the first translation defines the unit
    for k, r in enumerate(results[2:], start=2):
        assert r.scale_source is ScaleSource.RELATIVE and not r.metric
        ratio = np.linalg.norm(r.T_ref_cur[:3, 3]) * unit / np.linalg.norm(street.T_ref_cur(k)[:3, 3])
        assert ratio == pytest.approx(1.0, abs=1e-4)


def test_no_motion(street: SyntheticSequence) -> None:
    tracker = Tracker(CAMERA)
    state, _ = tracker.step(TrackerState(), FrameObservation(0, depth_hw=street.depths[0]))
    zero = np.zeros((192, 640, 2), np.float32)
    state, r = tracker.step(state, FrameObservation(1, flow=FlowPair(zero, zero)))
    assert r.method is TrackingMethod.NO_MOTION and np.allclose(r.T_w_cur, np.eye(4))


def test_pure_rotation_is_not_mistaken_for_translation(street: SyntheticSequence) -> None:
    R = cv2.Rodrigues(np.array([0.0, np.radians(2.0), np.radians(0.5)]))[0]
    T_ref_cur = se3_from_rt(R, np.zeros(3))
    depth = street.depths[0]
    # with no translation the flow does not depend on depth; backward flow from the same map is exact
    flow = FlowPair(
        flow_from_depth(depth, CAMERA.K, np.linalg.inv(T_ref_cur)),
        flow_from_depth(depth, CAMERA.K, T_ref_cur),
    )
    for depth_ref in (None, depth):
        tracker = Tracker(CAMERA)
        state, _ = tracker.step(TrackerState(), FrameObservation(0, depth_hw=depth_ref))
        _, r = tracker.step(state, FrameObservation(1, flow=flow))
        assert r.method in (TrackingMethod.ROTATION_ONLY, TrackingMethod.PNP), r.reason
        assert r.reason is not None and "homography" in r.reason
        assert so3_angle_deg(relative_se3(T_ref_cur, r.T_ref_cur)) < 1e-4
        assert np.linalg.norm(r.T_ref_cur[:3, 3]) < 1e-4


def test_planar_scene_falls_back_to_pnp() -> None:
    from dfvo_core.synthetic import StreetScene

    scene = StreetScene(half_width=1e6, far_z=1e6)  # the ground plane only
    scene.boxes = []
    T_ref_cur = se3_from_rt(cv2.Rodrigues(np.array([0.0, 0.01, 0.0]))[0], np.array([0.05, 0.0, 0.8]))
    d_ref = scene.render(CAMERA, np.eye(4))[1]
    d_cur = scene.render(CAMERA, T_ref_cur)[1]
    flow = exact_flow_pair(d_ref, d_cur, CAMERA.K, T_ref_cur)
    sky = d_ref > 1000
    fwd = flow.forward_hw2.copy()
    fwd[sky] = np.random.default_rng(0).normal(0, 5, (int(sky.sum()), 2))  # no consistent flow in the sky
    d_ref[sky] = d_cur[d_cur > 1000] = 0.0
    tracker = Tracker(CAMERA)
    state, _ = tracker.step(TrackerState(), FrameObservation(0, depth_hw=d_ref))
    _, r = tracker.step(state, FrameObservation(1, flow=FlowPair(fwd, flow.backward_hw2), depth_hw=d_cur))
    assert r.method is TrackingMethod.PNP and "homography" in (r.reason or "")
    assert np.linalg.norm(r.T_ref_cur[:3, 3] - T_ref_cur[:3, 3]) < 1e-4
    assert so3_angle_deg(relative_se3(T_ref_cur, r.T_ref_cur)) < 1e-4


def test_failed_selection_repeats_the_last_motion(street: SyntheticSequence) -> None:
    tracker = Tracker(CAMERA)
    state = TrackerState()
    for k in range(3):
        state, r = tracker.step(
            state, FrameObservation(k, flow=None if k == 0 else street.flow(k), depth_hw=street.depths[k])
        )
    rng = np.random.default_rng(0)
    noise = FlowPair(
        rng.normal(0, 5, (192, 640, 2)).astype(np.float32), rng.normal(0, 5, (192, 640, 2)).astype(np.float32)
    )
    _, lost = tracker.step(state, FrameObservation(3, flow=noise))
    assert lost.method is TrackingMethod.CONSTANT_MOTION and lost.state is TrackingState.LOST
    assert np.allclose(lost.T_ref_cur, r.T_ref_cur) and lost.reason


def test_bad_inputs_are_clear_errors(street: SyntheticSequence) -> None:
    tracker = Tracker(CAMERA)
    state, _ = tracker.step(TrackerState(), FrameObservation(5, depth_hw=street.depths[0]))
    with pytest.raises(FrameOrderError, match="does not follow"):
        tracker.step(state, FrameObservation(5, flow=street.flow(1)))
    with pytest.raises(InvalidInputError, match="flow is required"):
        tracker.step(state, FrameObservation(6))
    with pytest.raises(InvalidInputError, match="working size"):
        tracker.step(
            state,
            FrameObservation(6, flow=FlowPair(np.zeros((10, 10, 2), np.float32), np.zeros((10, 10, 2), np.float32))),
        )
    bad = street.flow(1).forward_hw2.copy()
    bad[3, 3] = np.nan
    with pytest.raises(InvalidInputError, match="NaN"):
        tracker.step(state, FrameObservation(6, flow=FlowPair(bad, bad)))
    with pytest.raises(InvalidInputError):
        tracker.step(state, FrameObservation(6, flow=street.flow(1), depth_hw=np.zeros((3, 3))))
    with pytest.raises(InvalidInputError):
        tracker.step(state, FrameObservation(6, flow=street.flow(1), translation_norm_m=float("nan")))
    with pytest.raises(InvalidInputError, match="undistorted"):
        Tracker(type(CAMERA)(100, 100, 50, 50, 100, 100, (0.1, 0, 0, 0, 0)))


def test_state_round_trip_and_determinism(street: SyntheticSequence) -> None:
    tracker = Tracker(CAMERA)
    state = TrackerState()
    for k in range(3):
        state, _ = tracker.step(
            state, FrameObservation(k, flow=None if k == 0 else street.flow(k), depth_hw=street.depths[k])
        )
    blob = state.to_bytes()
    restored = TrackerState.from_bytes(blob)
    assert restored.frame_index == 2 and np.array_equal(restored.T_w_ref, state.T_w_ref)
    assert restored.depth_ref_hw is not None and np.array_equal(restored.depth_ref_hw, state.depth_ref_hw)
    obs = FrameObservation(3, flow=street.flow(3), depth_hw=street.depths[3])
    _, a = tracker.step(state, obs)
    _, b = Tracker(CAMERA).step(restored, obs)
    assert np.array_equal(a.T_w_cur, b.T_w_cur)
    assert len(blob) < 2_000_000
    with pytest.raises(StateError):
        TrackerState.from_bytes(b"garbage")
    with pytest.raises(StateError):
        TrackerState.from_bytes(blob[:-10])
