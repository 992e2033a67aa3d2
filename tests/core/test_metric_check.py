"""Whether the metres are metres: the ground under the camera, the session's verdict, and the answer
that carries it."""

from __future__ import annotations

import numpy as np
import pytest

from dfvo_core import DfvoConfig, Frame, Intrinsics, VisualOdometry
from dfvo_core.config import DepthOrigin, MetricConfig
from dfvo_core.metric_check import MetricEvidence, fit_ground, judge
from dfvo_core.odometry import OdometryState
from dfvo_core.synthetic import RoomScene, StreetScene, handheld_trajectory, street_trajectory
from dfvo_core.types import MetricVerdict

CAM = Intrinsics(370.0, 370.0, 319.5, 95.5, 640, 192)
NETWORK = MetricConfig(origin=DepthOrigin.NETWORK, camera_height_m=(1.5, 1.8))


class _Depth:
    """A depth source that returns the scene's exact depth times ``factor`` (a network's metres off by
    that much)."""

    name = "scaled"

    def __init__(self, depths: dict[int, np.ndarray], factor: float) -> None:
        self.depths, self.factor = depths, factor

    def depth(self, frame: object) -> np.ndarray:
        return self.depths[frame.index] * np.float32(self.factor)  # type: ignore[attr-defined]


def test_the_ground_under_a_street_camera_is_found_at_its_height() -> None:
    scene = StreetScene(seed=3, ground_y=1.65)
    for T in street_trajectory(4, seed=3):
        _, depth = scene.render(CAM, T)
        fit = fit_ground(depth, CAM.K, NETWORK)
        assert fit is not None and fit.height_m == pytest.approx(1.65 - T[1, 3], rel=0.03) and fit.tilt_deg < 3
        scaled = fit_ground(depth * 10.0, CAM.K, NETWORK)  # the same picture, metres 10x too large
        assert scaled is not None and scaled.height_m == pytest.approx(10 * fit.height_m, rel=1e-6)


def test_a_room_seen_by_a_handheld_camera_has_no_ground_below_it() -> None:
    room = RoomScene(seed=1)
    cam = Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)
    fits = [fit_ground(room.render(cam, T)[1], cam.K, NETWORK) for T in handheld_trajectory(6, "orbit", seed=1)]
    assert all(f is None or f.tilt_deg <= NETWORK.max_tilt_deg for f in fits)
    assert sum(f is None for f in fits) >= 3  # mostly walls and furniture: no judgement from them


def test_verdicts() -> None:
    sensor = MetricConfig()
    assert judge(MetricEvidence(), sensor, has_depth=True) == (MetricVerdict.TRUE, 1.0)
    assert judge(MetricEvidence(), NETWORK, has_depth=False)[0] is MetricVerdict.FALSE
    few = MetricEvidence((1.6,) * (NETWORK.min_frames - 1))
    assert judge(few, NETWORK, has_depth=True)[0] is MetricVerdict.UNCERTAIN
    unnamed = MetricConfig(origin=DepthOrigin.NETWORK)  # a network whose contract names no heights
    assert judge(MetricEvidence((1.6,) * 20), unnamed, has_depth=True)[0] is MetricVerdict.UNCERTAIN
    cases = {1.65: MetricVerdict.TRUE, 2.1: MetricVerdict.TRUE, 2.8: MetricVerdict.UNCERTAIN,
             4.0: MetricVerdict.FALSE, 0.5: MetricVerdict.FALSE, 16.0: MetricVerdict.FALSE}  # fmt: skip
    confidences = {}
    for height, expected in cases.items():
        verdict, confidences[height] = judge(MetricEvidence((height,) * 10), NETWORK, has_depth=True)
        assert verdict is expected, height
    assert confidences[1.65] == 1.0 and confidences[2.8] > confidences[4.0] > confidences[16.0]
    # the window: old evidence leaves it
    evidence = MetricEvidence()
    fit = fit_ground(StreetScene(seed=0).render(CAM, np.eye(4))[1], CAM.K, NETWORK)
    for _ in range(40):
        evidence = evidence.add(fit, NETWORK.window)
    assert len(evidence.heights_m) == NETWORK.window


@pytest.mark.parametrize(("factor", "expected"), [(1.0, MetricVerdict.TRUE), (4.0, MetricVerdict.FALSE)])
def test_a_session_says_whether_its_network_metres_hold(factor: float, expected: MetricVerdict) -> None:
    """The same drive tracked with the scene's depth as a network's, right and 4x too large (a network
    off its training cameras): the frames are marked metric only in the first case, the verdict is in
    the answer, and it survives the checkpoint."""
    from dfvo_core.sources import DisFlow

    scene = StreetScene(seed=5, ground_y=1.65)
    poses = street_trajectory(9, seed=5)
    renders = [scene.render(CAM, T) for T in poses]
    depths = {k: d for k, (_, d) in enumerate(renders)}
    config = DfvoConfig().merged({"metric": NETWORK.model_dump(mode="json")})
    vo = VisualOdometry(CAM, DisFlow(), _Depth(depths, factor), config)
    state, results = OdometryState(), []
    for k, (grey, _) in enumerate(renders):
        state, result = vo.process(state, Frame(k, grey))
        results.append(result)
        state = OdometryState.from_bytes(state.to_bytes())  # as a service resumes it
    early, late = results[: NETWORK.min_frames - 1], results[NETWORK.min_frames :]
    assert all(r.metric_verdict is MetricVerdict.UNCERTAIN and not r.metric for r in early)
    assert all(r.metric_verdict is expected for r in late), [(r.metric_verdict, r.ground_height_m) for r in results]
    assert all(r.ground_height_m == pytest.approx(1.65 * factor, rel=0.08) for r in results)
    moving = [r for r in late if r.scale_source.value in ("depth", "pnp")]
    assert moving and all(r.metric == (expected is MetricVerdict.TRUE) for r in moving)
    assert len(state.metric.heights_m) == len(results)
    assert results[-1].diagnostics()["scale_confidence"] == results[-1].scale_confidence


def test_the_depth_source_sets_what_is_judged() -> None:
    """Network depth is judged against the heights its contract names; sensor depth is metric as it is."""
    from models.recipe import DepthKind, FlowKind, SourceRecipe, config_for
    from models.registry import DEFAULT_SET, model_sets

    default = model_sets()[DEFAULT_SET]
    network = config_for(SourceRecipe.resolve(DepthKind.MODEL, FlowKind.DIS, default), DfvoConfig()).metric
    assert network.origin is DepthOrigin.NETWORK and network.camera_height_m == (1.5, 1.8)
    stereo = SourceRecipe.resolve(DepthKind.STEREO, FlowKind.DIS, default, stereo_baseline_m=0.54)
    assert config_for(stereo, DfvoConfig()).metric.origin is DepthOrigin.SENSOR
    mine = DfvoConfig().merged({"metric": {"camera_height_m": [0.9, 1.2]}})  # a user's own camera heights win
    assert config_for(SourceRecipe.resolve(DepthKind.MODEL, FlowKind.DIS, default), mine).metric.camera_height_m == (
        0.9,
        1.2,
    )
