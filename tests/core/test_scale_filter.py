"""The scale filter for a depth network's metres (``[scale] relative_sigma``): on a rendered street with exact
flow, a depth that errs by a scale of its own in every frame (as a network's does) gives steadier translation
lengths filtered than alone, the relative scale it reports is what the triangulation carried, and the filter's
state survives a checkpoint."""

from __future__ import annotations

import numpy as np
import pytest

from dfvo_core import DfvoConfig, FlowPair, FrameObservation, Tracker, TrackerState, TrackingMethod
from dfvo_core.scale import depth_pairs_for_scale, sample_depth_strided, scale_from_median_ratio
from dfvo_core.scale_config import ScaleConfig
from dfvo_core.scale_filter import carried_depth, filter_scale
from dfvo_core.se3 import se3_from_rt
from dfvo_core.synthetic import StreetScene, street_trajectory
from dfvo_core.triangulation import depth_from_backward_flow
from dfvo_core.types import Correspondences, FrameResult
from tests.conftest import CAMERA, SyntheticSequence

FILTERED = {"metric": {"origin": "network"}, "scale": {"relative_sigma": 0.005},
            "tracking": {"choice": "fallback"}}  # fmt: skip
FRAMES = 16
NETWORK_ERROR_LOG_SIGMA = 0.05


@pytest.fixture(scope="module")
def long_street() -> SyntheticSequence:
    scene = StreetScene(seed=5)
    poses = street_trajectory(FRAMES, step_m=1.0, seed=5)
    rendered = [scene.render(CAMERA, T) for T in poses]
    return SyntheticSequence(CAMERA, poses, [d for _, d in rendered], [i for i, _ in rendered])


def network_like(street: SyntheticSequence) -> list[np.ndarray]:
    """Each frame's exact depth times a scale error of its own (log-normal, σ 5 %), as a depth network errs."""
    errors = np.random.default_rng(11).normal(0.0, NETWORK_ERROR_LOG_SIGMA, len(street.depths))
    return [d * np.float32(np.exp(e)) for d, e in zip(street.depths, errors, strict=True)]


def track(street: SyntheticSequence, depths: list[np.ndarray], config: DfvoConfig,
          state: TrackerState | None = None, start: int = 0, stop: int = FRAMES,
          ) -> tuple[TrackerState, list[FrameResult]]:  # fmt: skip
    tracker, state, results = Tracker(CAMERA, config), state or TrackerState(), []
    for k in range(start, stop):
        obs = FrameObservation(k, float(k), None if k == 0 else street.flow(k), depths[k])
        state, r = tracker.step(state, obs)
        results.append(r)
    return state, results


def length_errors(street: SyntheticSequence, results: list[FrameResult]) -> np.ndarray:
    """log(estimated / true translation length) of every frame after the first."""
    return np.array([np.log(np.linalg.norm(r.T_ref_cur[:3, 3]) / np.linalg.norm(street.T_ref_cur(k)[:3, 3]))
                     for k, r in enumerate(results) if k > 0])  # fmt: skip


def test_the_filter_steadies_a_network_scale(long_street: SyntheticSequence) -> None:
    depths = network_like(long_street)
    _, alone = track(long_street, depths, DfvoConfig().merged({**FILTERED, "scale": {"relative_sigma": 0.0}}))
    _, filtered = track(long_street, depths, DfvoConfig().merged(FILTERED))
    assert all(r.method is TrackingMethod.ESSENTIAL for r in alone[1:] + filtered[1:])
    assert all(r.scale_network is None and r.scale_relative is None for r in alone)
    # what the filter removes is the change of the length error from frame to frame (what bends a trajectory
    # and a 7-DoF alignment leaves); an offset the first frames share stays (the metres' error), fading slowly.
    # Over eight seeds of the errors the filtered change was 0.11-0.26x the network's alone
    jitter_alone = float(np.std(np.diff(length_errors(long_street, alone))))
    jitter_filtered = float(np.std(np.diff(length_errors(long_street, filtered))))
    assert jitter_alone > NETWORK_ERROR_LOG_SIGMA  # the network's own errors (√2 σ), unfiltered
    assert jitter_filtered < 0.4 * jitter_alone
    for k in range(2, FRAMES):
        r, before = filtered[k], filtered[k - 1]
        # the network's scale is what it was alone; the relative one carries the previous frame's (exact flow)
        assert r.scale_network == pytest.approx(alone[k].scale, rel=1e-9)
        carried = before.scale * np.linalg.norm(long_street.T_ref_cur(k)[:3, 3]) / np.linalg.norm(
            long_street.T_ref_cur(k - 1)[:3, 3])
        assert r.scale_relative == pytest.approx(carried, rel=2e-3)
        assert r.scale is not None and r.scale_network is not None and r.scale_relative is not None
        low, high = sorted((r.scale_relative, r.scale_network))
        assert low <= r.scale + 1e-12 and r.scale <= high + 1e-12


def test_the_filter_resumes_from_a_checkpoint(long_street: SyntheticSequence) -> None:
    depths, config = network_like(long_street), DfvoConfig().merged(FILTERED)
    _, straight = track(long_street, depths, config)
    state, first = track(long_street, depths, config, stop=6)
    assert state.scale_log_var is not None and state.scale_depth_ref_hw is not None and state.mono_depth_ref_hw is None
    resumed = TrackerState.from_bytes(state.to_bytes())
    assert resumed.scale_log_var == state.scale_log_var
    _, rest = track(long_street, depths, config, resumed, start=6)
    for a, b in zip(straight, first + rest, strict=True):
        assert np.array_equal(a.T_w_cur, b.T_w_cur) and a.scale == b.scale


def test_a_sensor_depth_is_never_filtered(long_street: SyntheticSequence) -> None:
    config = DfvoConfig().merged({**FILTERED, "metric": {"origin": "sensor"}})
    state, results = track(long_street, long_street.depths, config, stop=5)
    assert state.scale_log_var is None and state.mono_depth_ref_hw is None and state.scale_depth_ref_hw is None
    assert all(r.scale_network is None for r in results)


def test_an_older_checkpoint_has_no_filter_state() -> None:
    meta, arrays = TrackerState(frame_index=3, scale=1.5).to_parts()
    del meta["scale_log_var"]
    assert TrackerState.from_parts(meta, arrays).scale_log_var is None


def test_median_ratio_and_parallax_bound() -> None:
    assert scale_from_median_ratio(np.ones(5), np.ones(5), 10).scale is None
    z = np.linspace(1.0, 2.0, 101)
    assert scale_from_median_ratio(z, 3.0 * z, 10).scale == pytest.approx(3.0)
    # two points straight ahead, at 1 m and 40 m, the camera 0.1 m to the right: only the near one, whose rays
    # meet at a wide angle passes a 3° bound
    K = CAMERA.K
    X = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 40.0]])
    t = np.array([0.1, 0.0, 0.0])
    ref = (K @ X.T).T
    cur = (K @ (X - t).T).T
    corr = Correspondences(ref[:, :2] / ref[:, 2:], cur[:, :2] / cur[:, 2:], np.zeros(2))
    depth = np.zeros((CAMERA.height, CAMERA.width), np.float32)
    depth[:, :] = 1.0
    T = se3_from_rt(np.eye(3), t)
    z_all, _ = depth_pairs_for_scale(corr, T[:3, :3], T[:3, 3], K, depth, in_ref=True)
    z_wide, _ = depth_pairs_for_scale(corr, T[:3, :3], T[:3, 3], K, depth, in_ref=True, min_parallax_deg=3.0)
    assert len(z_all) == 2 and len(z_wide) == 1 and z_wide[0] == pytest.approx(1.0)


def test_a_strided_triangulation_is_the_full_one_at_its_pixels(long_street: SyntheticSequence) -> None:
    flow, T = long_street.flow(3), long_street.T_ref_cur(3)
    consistent = np.ones(flow.backward_hw2.shape[:2], bool)
    full = depth_from_backward_flow(flow.backward_hw2, consistent, CAMERA.K, T, 1.0)
    coarse = depth_from_backward_flow(flow.backward_hw2, consistent[::2, ::2], CAMERA.K, T, 1.0, stride=2)
    assert coarse.shape == (96, 320) and (coarse > 0).mean() > 0.3
    assert np.array_equal(coarse, full[::2, ::2])


def test_the_filter_step_by_the_numbers() -> None:
    cfg = ScaleConfig(relative_sigma=0.01, network_sigma=0.03, network_gate_sigma=2.0)
    alone = filter_scale(2.0, None, 1e-4, cfg)
    assert alone.scale == 2.0 and alone.log_var == pytest.approx(9e-4) and alone.relative is None
    prior_var = 1e-4 + 1e-4  # the last variance plus the carried scale's σ²
    gain = prior_var / (prior_var + 9e-4)
    near = filter_scale(1.02, 1.0, 1e-4, cfg)  # within the gate: the textbook update
    assert np.log(near.scale) == pytest.approx(gain * np.log(1.02))
    assert near.log_var == pytest.approx((1 - gain) * prior_var) and near.relative == 1.0
    outlier = filter_scale(0.33, 1.0, 1e-4, cfg)  # a network frame at a third of the length: bounded at 2σ
    bound = 2.0 * np.sqrt(prior_var + 9e-4)
    assert np.log(outlier.scale) == pytest.approx(-gain * bound)
    assert outlier.scale > 0.97  # it moves the scale by 3 %, not to a third


def test_standing_still_keeps_the_filter(long_street: SyntheticSequence) -> None:
    depths, config = network_like(long_street), DfvoConfig().merged(FILTERED)
    tracker = Tracker(CAMERA, config)
    state, _ = track(long_street, depths, config, stop=5)
    zero = np.zeros((CAMERA.height, CAMERA.width, 2), np.float32)
    still, r = tracker.step(state, FrameObservation(5, 5.0, FlowPair(zero, zero), depths[4]))
    assert r.method is TrackingMethod.NO_MOTION
    assert still.scale_log_var == state.scale_log_var and still.scale_depth_ref_hw is state.scale_depth_ref_hw


def test_a_strided_map_is_read_at_the_nearest_pixel_it_has() -> None:
    small = np.arange(12, dtype=np.float16).reshape(3, 4)  # every 2nd pixel of a 6x8 image
    kp = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [2.9, 2.2], [7.0, 5.0], [6.4, 4.6]])
    # halves to even (x 1 → column 0, x 3 → column 2); x 7 and y 5 → the last column and row, not beyond them
    assert sample_depth_strided(small, kp, 2).tolist() == [0.0, 0.0, 2.0, 5.0, 11.0, 11.0]


def test_depths_beyond_half_precision_are_dropped_not_infinite() -> None:
    h, w = 8, 8
    K = np.array([[8.0, 0.0, 3.5], [0.0, 8.0, 3.5], [0.0, 0.0, 1.0]])
    backward = np.zeros((h, w, 2), np.float32)
    backward[..., 0] = 1e-4  # a hair of flow for a metre to the right: every pixel 80 km away
    backward[:4, :, 0] = 0.2  # and the top half 40 m away
    T = se3_from_rt(np.eye(3), np.array([1.0, 0.0, 0.0]))
    cfg = ScaleConfig(relative_min_parallax_deg=1e-6, relative_depth_stride=1)
    assert depth_from_backward_flow(backward, np.ones((h, w), bool), K, T, 1e-6)[4:].min() > 7e4  # > float16's max
    depth = carried_depth(backward, np.ones((h, w), bool), K, T, cfg)
    assert depth.dtype == np.float16 and np.isfinite(depth).all()
    assert (depth[4:] == 0).all() and np.allclose(depth[:4], 40.0, rtol=1e-3)
