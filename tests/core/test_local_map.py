"""The local map: tracks chained through the flow, the windowed bundle adjustment, keyframes, and a
map that is part of the state (resumable bit for bit, bounded)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dfvo_core import DfvoConfig, FlowPair, Frame, OdometryState, StateError, VisualOdometry
from dfvo_core.bundle import adjust_bundle, odometry_residuals, odometry_residuals_jacobian
from dfvo_core.errors import ConfigError
from dfvo_core.local_map import MapState, refined_trajectory
from dfvo_core.revisit import KeyframeArchive
from dfvo_core.se3 import se3_inverse
from dfvo_core.sources import DisFlow, SensorDepth
from dfvo_core.synthetic import RoomScene, exact_flow_pair, handheld_trajectory
from dfvo_core.tracks import previous_frame_points, propagate_tracks, seed_pixels
from service.bench.bundle import K as BENCH_K
from service.bench.bundle import synthetic_window
from tests.conftest import CAMERA, SyntheticSequence

MAP = DfvoConfig().merged({"map": {"enabled": True}})


def test_tracks_follow_the_flow_and_end_where_it_is_inconsistent() -> None:
    h, w = 48, 64
    fwd = np.zeros((h, w, 2), np.float32)
    fwd[...] = (2.5, -1.0)
    bwd = -fwd.copy()
    bwd[:, 40:] += 3.0  # the backward flow disagrees on the right
    uv = np.array([[10.0, 20.0], [30.25, 10.5], [50.0, 20.0], [62.0, 20.0], [np.nan, np.nan]])
    out = propagate_tracks(uv, FlowPair(fwd, bwd), fb_threshold_px=0.5)
    assert np.allclose(out[:2], uv[:2] + np.array([2.5, -1.0]))
    assert np.isnan(out[2:]).all()  # inconsistent, leaving the image, already lost


def test_seeds_avoid_depth_edges_and_cells_already_full() -> None:
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (64, 64)).astype(np.uint8)
    depth = np.full((64, 64), 2.0, np.float32)
    depth[:, 32:] = 6.0  # a depth edge down the middle
    depth[:16] = 0.0  # no depth at the top
    occupied = np.array([[5.0, 40.0]] * 4)  # the bottom-left cell is full
    seeds = seed_pixels(image, depth, occupied, (2, 2), per_cell=4, at_most=100)
    assert len(seeds) == 12
    assert (seeds[:, 1] >= 16).all() and (np.abs(seeds[:, 0] - 31.5) > 4).all()  # the default margin, 4 px
    assert not ((seeds[:, 0] < 32) & (seeds[:, 1] >= 32)).any()
    assert np.array_equal(seeds, seed_pixels(image, depth, occupied, (2, 2), per_cell=4, at_most=100))
    near = seed_pixels(image, depth, occupied, (2, 2), per_cell=4, at_most=100, edge_margin_px=1)
    assert (np.abs(near[:, 0] - 31.5) > 1).all() and (np.abs(near[:, 0] - 31.5) < 4).any()


def test_bundle_adjustment_recovers_perturbed_poses_and_flags_outliers() -> None:
    rng = np.random.default_rng(0)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    n_kf, n_pts = 5, 200
    T_w = np.tile(np.eye(4), (n_kf, 1, 1))
    for k in range(n_kf):
        T_w[k, :3, :3] = Rotation.from_rotvec([0, 0.03 * k, 0.01 * k]).as_matrix()
        T_w[k, :3, 3] = [0.1 * k, 0.02 * k, 0.25 * k]
    X = np.column_stack([rng.uniform(-3, 3, n_pts), rng.uniform(-2, 2, n_pts), rng.uniform(4, 12, n_pts)])
    T_c_w = se3_inverse(T_w)
    Pc = np.einsum("kij,pj->kpi", T_c_w[:, :3, :3], X) + T_c_w[:, None, :3, 3]
    obs = Pc[..., :2] / Pc[..., 2:] * 500 + (320, 240) + rng.normal(0, 0.3, (n_kf, n_pts, 2))
    obs[rng.random((n_kf, n_pts)) > 0.8] = np.nan
    obs[2, :10] += 25.0  # wrong tracks
    depth = Pc[..., 2] * (1 + rng.normal(0, 0.02, (n_kf, n_pts)))
    start = T_c_w.copy()
    for k in range(1, n_kf):
        start[k, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix() @ start[k, :3, :3]
        start[k, :3, 3] += rng.normal(0, 0.05, 3)
    X0 = X + rng.normal(0, 0.1, X.shape)
    r = adjust_bundle(K, start, X0, obs.astype(np.float32), depth.astype(np.float32), pixel_sigma_px=0.3,
                      depth_sigma_rel=0.02, max_evaluations=12)  # fmt: skip
    assert np.array_equal(r.T_c_w_k44[0], start[0])  # the gauge
    before = [np.linalg.norm(se3_inverse(start[k])[:3, 3] - T_w[k, :3, 3]) for k in range(1, n_kf)]
    after = [np.linalg.norm(se3_inverse(r.T_c_w_k44[k])[:3, 3] - T_w[k, :3, 3]) for k in range(1, n_kf)]
    assert max(after) < 0.1 * min(before) and r.cost_after < 0.1 * r.cost_before
    seen = np.isfinite(obs[2, :10, 0])
    assert not r.inlier_kp[2, :10][seen].any()  # the wrong tracks are found out
    assert r.inlier_kp[np.isfinite(obs[..., 0])].mean() > 0.9


def test_a_redescending_cost_lets_many_wrong_tracks_go() -> None:
    """A fifth of the tracks sliding away, 5–30 px by the last keyframe (what wrong tracks do on a road),
    in `dfvo bench bundle`'s windows: Huber still feels each of them, Cauchy lets them go and lands closer
    to the truth (measured over three windows: 0.024 against 0.012 m, the worst keyframe's error)."""
    errors: dict[str, list[float]] = {"huber": [], "cauchy": []}
    for seed in range(3):
        w = synthetic_window(5, 300, seed)
        rng = np.random.default_rng(seed + 10)
        n_kf, n_pts = w["obs"].shape[:2]
        sliding = rng.random(n_pts) < 0.2
        drift = rng.uniform(5, 30, n_pts)[:, None] * rng.choice([-1.0, 1.0], (n_pts, 2))
        obs = w["obs"].copy()
        obs[1:, sliding] += ((np.arange(1, n_kf)[:, None, None] / (n_kf - 1)) * drift[sliding][None]).astype(np.float32)
        for loss, out in errors.items():
            r = adjust_bundle(BENCH_K, w["start"], w["X0"], obs, w["depth"], pixel_sigma_px=0.5, depth_sigma_rel=0.03,
                              loss=loss, max_evaluations=12)  # fmt: skip
            worst = max(np.linalg.norm(se3_inverse(r.T_c_w_k44[k])[:3, 3] - w["T_w"][k, :3, 3]) for k in range(1, n_kf))
            out.append(float(worst))
    assert np.mean(errors["cauchy"]) < 0.6 * np.mean(errors["huber"])


def test_the_odometry_prior_s_jacobian_is_its_residuals_derivative() -> None:
    """The analytic ∂(motion prior)/∂poses against central differences, in the left perturbations the
    adjustment steps in (R ← Exp(δ)·R, t ← Exp(δ)·(t − v) + v; v moves t), with the window's poses and
    updates away from the prior and from zero, two keyframes fixed or one."""
    rng = np.random.default_rng(7)
    n_kf = 5
    R = Rotation.from_rotvec(rng.normal(0, 0.3, (n_kf, 3))).as_matrix()
    t, v = rng.normal(0, 1.0, (n_kf, 3)), rng.normal(0, 0.2, (n_kf, 3))
    prior = np.tile(np.eye(4), (n_kf, 1, 1))
    prior[1:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.2, (n_kf - 1, 3))).as_matrix()
    prior[1:, :3, 3] = rng.normal(0, 0.5, (n_kf - 1, 3))
    sigma_t = rng.uniform(0.01, 0.05, n_kf - 1)
    for fixed in (1, 2):
        v_free = v.copy()
        v_free[:fixed] = 0.0
        J = odometry_residuals_jacobian(R, t, v_free, prior, sigma_t, 0.3, fixed)
        assert J.shape == (6 * (n_kf - 1), 6 * (n_kf - fixed))
        J_num = np.zeros_like(J)
        h = 1e-6
        for k in range(fixed, n_kf):
            for c in range(6):
                step = np.zeros(3)
                step[c % 3] = h
                out = []
                for sign in (1.0, -1.0):
                    R1, t1 = R.copy(), t.copy()
                    if c < 3:
                        dR = Rotation.from_rotvec(sign * step).as_matrix()
                        R1[k], t1[k] = dR @ R[k], dR @ (t[k] - v_free[k]) + v_free[k]
                    else:
                        t1[k] = t[k] + sign * step
                    out.append(odometry_residuals(R1, t1, prior, sigma_t, 0.3))
                J_num[:, 6 * (k - fixed) + c] = (out[0] - out[1]) / (2 * h)
        assert np.abs(J - J_num).max() < 1e-5 * np.abs(J_num).max()


def test_refined_trajectory_moves_frames_with_their_keyframe() -> None:
    def at(x: float) -> np.ndarray:
        T = np.eye(4)
        T[0, 3] = x
        return T

    # a keyframe's own adjustment is its online pose; a later one moves it and the frames after it
    frames = [(0, at(0.0), True, ()), (1, at(1.0), False, ()), (2, at(2.5), True, ((2, at(2.5)),)),
              (3, at(3.5), False, ((2, at(2.2)),)), (4, at(4.5), False, ())]  # fmt: skip
    out = refined_trajectory(frames)
    assert [out[k][0, 3] for k in range(5)] == pytest.approx([0.0, 1.0, 2.2, 3.2, 4.2])


@pytest.fixture(scope="module")
def room() -> SyntheticSequence:
    scene = RoomScene(seed=2)
    poses = handheld_trajectory(24, "orbit", seed=2)
    rendered = [scene.render(CAMERA, T) for T in poses]
    return SyntheticSequence(CAMERA, poses, [d for _, d in rendered], [i for i, _ in rendered])


def _frames(seq: SyntheticSequence) -> list[Frame]:
    return [Frame(k, img, k / 30, depth_m=d) for k, (img, d) in enumerate(zip(seq.images, seq.depths, strict=True))]


def test_the_map_is_part_of_the_state_bounded_and_resumable(room: SyntheticSequence) -> None:
    vo = VisualOdometry(CAMERA, DisFlow(), SensorDepth(), MAP)
    frames = _frames(room)
    straight, states = [], []
    state = OdometryState()
    for f in frames:
        state, r = vo.process(state, f)
        straight.append(r)
        states.append(state)
    assert straight[0].keyframe and sum(r.keyframe for r in straight) >= 3
    assert any(r.revisions for r in straight) and all(r.map_points > 0 for r in straight[1:])
    cfg = MAP.map
    sizes = [len(s.map.frames_k) for s in states]
    assert max(sizes) <= cfg.window and max(len(s.map.X_w_p3) for s in states) <= cfg.max_points + 16 * 8 * 3
    kept = states[-1].map.archive.nbytes  # the keyframes to return to: bounded by their number
    assert 0 < kept <= KeyframeArchive.max_nbytes(cfg.revisit, CAMERA.height, CAMERA.width)
    assert states[-1].map.nbytes - kept < 200_000
    # resumed from bytes at every frame, as a service does: the same poses, bit for bit
    state, resumed = OdometryState(), []
    for f in frames:
        state = OdometryState.from_bytes(state.to_bytes())
        state, r = vo.process(state, f)
        resumed.append(r)
    for a, b in zip(straight, resumed, strict=True):
        assert np.array_equal(a.T_w_cur, b.T_w_cur) and a.keyframe == b.keyframe
    # and it tracks: the end point within 2 cm of the truth on this 24-frame hand-held arc
    gt = np.linalg.inv(room.poses[0]) @ room.poses[-1]
    assert np.linalg.norm(straight[-1].T_w_cur[:3, 3] - gt[:3, 3]) < 0.02


def test_without_depth_there_is_no_map_and_a_broken_map_is_an_error(room: SyntheticSequence) -> None:
    vo = VisualOdometry(CAMERA, DisFlow(), None, MAP)
    state = OdometryState()
    for f in _frames(room)[:3]:
        state, r = vo.process(state, Frame(f.index, f.image, f.timestamp))
        assert not r.keyframe and state.map.empty
    arrays = MapState(frames_k=np.array([0]), T_w_kf_k44=np.eye(4)[None]).to_arrays()
    del arrays["map_uv_p2"]
    with pytest.raises(StateError, match="incomplete"):
        MapState.from_arrays(arrays)
    arrays = MapState(frames_k=np.array([0, 1]), T_w_kf_k44=np.eye(4)[None]).to_arrays()
    with pytest.raises(StateError, match="inconsistent"):
        MapState.from_arrays(arrays)


def test_a_turn_on_the_spot_takes_keyframes_only_without_rotation_compensation() -> None:
    """A camera turning 1°/frame in place: raw track motion passes 12 px every ~2 frames; less the
    rotation's share, nothing moves, and only the tracked-points and gap rules take keyframes."""
    scene = RoomScene(seed=2)
    start = handheld_trajectory(1, "orbit", seed=2)[0]
    poses = []
    for k in range(12):
        T = start.copy()
        T[:3, :3] = start[:3, :3] @ Rotation.from_rotvec([0.0, np.deg2rad(1.0) * k, 0.0]).as_matrix()
        poses.append(T)
    rendered = [scene.render(CAMERA, T) for T in poses]
    frames = [Frame(k, img, k / 30, depth_m=d) for k, (img, d) in enumerate(rendered)]
    counts = {}
    for compensate in (False, True):
        vo = VisualOdometry(CAMERA, DisFlow(), SensorDepth(),
                            MAP.merged({"map": {"parallax_without_rotation": compensate}}))  # fmt: skip
        counts[compensate] = sum(r.keyframe for r in vo.run(frames))
    assert counts[False] >= 5 and counts[True] <= 3, counts


def test_a_map_with_no_points_and_frames_without_depth_or_flow_do_not_break_it(room: SyntheticSequence) -> None:
    """A first keyframe that seeds nothing (no valid depth) is tracked on; a frame without depth moves
    the tracks but takes no keyframe; without flow the tracks end."""
    from dfvo_core.local_map import LocalMap

    local = LocalMap(CAMERA.K, MAP.map, 0.03, 5.0)
    flat = np.zeros_like(room.depths[0], dtype=np.float32)
    state, first = local.step(MapState(), 0, np.eye(4), None, flat, room.images[0], True)
    assert first.keyframe and len(state.X_w_p3) == 0
    state, _ = local.step(state, 1, np.eye(4), room.flow(1), flat, room.images[1], True, room.images[0])
    state, _ = local.step(MapState(), 0, np.eye(4), None, room.depths[0].astype(np.float32), room.images[0], True)
    moved, update = local.step(state, 1, np.eye(4), room.flow(1), None, room.images[1], True, room.images[0])
    assert not update.keyframe and np.isfinite(moved.uv_p2[:, 0]).sum() > 0.5 * len(moved.uv_p2)
    assert not np.array_equal(moved.uv_p2, state.uv_p2, equal_nan=True)  # they followed the flow
    lost, _ = local.step(moved, 2, np.eye(4), None, None, room.images[2], True)
    assert np.isnan(lost.uv_p2).all()


def test_a_small_evaluation_budget_still_takes_steps() -> None:
    rng = np.random.default_rng(1)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    X = np.column_stack([rng.uniform(-2, 2, 80), rng.uniform(-1, 1, 80), rng.uniform(4, 8, 80)])
    T_c_w = np.tile(np.eye(4), (2, 1, 1))
    T_c_w[1, 0, 3] = -0.3
    Pc = np.einsum("kij,pj->kpi", T_c_w[:, :3, :3], X) + T_c_w[:, None, :3, 3]
    obs = (Pc[..., :2] / Pc[..., 2:] * 500 + (320, 240)).astype(np.float32)
    start = T_c_w.copy()
    start[1, :3, 3] += (0.02, -0.01, 0.03)
    for budget in (2, 3, 6):
        r = adjust_bundle(K, start, X, obs, Pc[..., 2].astype(np.float32), max_evaluations=budget)
        assert r.cost_after < 0.5 * r.cost_before, budget


def test_a_point_seen_once_moves_with_its_keyframe() -> None:
    rng = np.random.default_rng(2)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    X = np.column_stack([rng.uniform(-2, 2, 60), rng.uniform(-1, 1, 60), rng.uniform(4, 8, 60)])
    T_c_w = np.tile(np.eye(4), (3, 1, 1))
    T_c_w[1, 0, 3], T_c_w[2, 0, 3] = -0.2, -0.4
    Pc = np.einsum("kij,pj->kpi", T_c_w[:, :3, :3], X) + T_c_w[:, None, :3, 3]
    obs = (Pc[..., :2] / Pc[..., 2:] * 500 + (320, 240)).astype(np.float32)
    depth = Pc[..., 2].astype(np.float32)
    obs[:2, -1], depth[:2, -1] = np.nan, np.nan  # the last point: only keyframe 2 sees it
    start = T_c_w.copy()
    start[2, :3, 3] += (0.03, 0.0, -0.02)
    r = adjust_bundle(K, start, X, obs, depth, max_evaluations=6)
    ray = np.linalg.solve(K, [*obs[2, -1].astype(float), 1.0]) * depth[2, -1]
    T_w_2 = se3_inverse(r.T_c_w_k44[2])
    assert np.allclose(r.X_w_p3[-1], T_w_2[:3, :3] @ ray + T_w_2[:3, 3], atol=1e-9)
    assert np.linalg.norm(se3_inverse(r.T_c_w_k44[2])[:3, 3] - se3_inverse(T_c_w[2])[:3, 3]) < 0.005


def test_the_map_is_on_by_default_for_depth_images_only() -> None:
    """``enabled = "auto"`` (the default) is decided by the depth: on for a depth camera's images, off for
    stereo, a depth network and no depth (README: The local map); a user's true or false stays as it is,
    and a tracker built directly, with nothing to decide by, keeps no map."""
    from models.recipe import DepthKind, FlowKind, SourceRecipe, config_for
    from models.registry import DEFAULT_SET, model_sets

    default = model_sets()[DEFAULT_SET]

    def recipe(kind: DepthKind) -> SourceRecipe:
        return SourceRecipe.resolve(kind, FlowKind.DIS, default, stereo_baseline_m=0.5)

    assert DfvoConfig().map.enabled == "auto" and not DfvoConfig().map.on
    decided = {kind: config_for(recipe(kind), DfvoConfig()).map.enabled for kind in DepthKind}
    assert decided == {DepthKind.MODEL: False, DepthKind.STEREO: False, DepthKind.IMAGE: True, DepthKind.NONE: False}
    off = DfvoConfig().merged({"map": {"enabled": False}})
    assert config_for(recipe(DepthKind.IMAGE), off).map.enabled is False
    on = DfvoConfig().merged({"map": {"enabled": True}})
    assert config_for(recipe(DepthKind.MODEL), on).map.enabled is True
    assert VisualOdometry(CAMERA, DisFlow(), SensorDepth(), DfvoConfig()).local_map is None
    with pytest.raises(ConfigError):
        DfvoConfig().merged({"map": {"enabled": "sometimes"}})


def test_a_tracked_point_takes_no_depth_prior_across_a_depth_edge() -> None:
    """The map reads depth as the scale does: bilinear in inverse depth on a smooth surface, nothing where
    the four pixels around a point straddle a depth edge, nothing where there is no depth or no point."""
    from dfvo_core.local_map import _depth_at

    depth = np.full((8, 8), 2.0, np.float32)
    depth[:, 4:] = 6.0
    depth[6:, :2] = 0.0
    uv = np.array([[1.5, 2.5], [3.5, 2.5], [5.5, 2.5], [0.5, 6.5], [np.nan, np.nan]])
    z = _depth_at(depth, uv)
    assert z[0] == pytest.approx(2.0) and z[2] == pytest.approx(6.0)
    assert np.isnan(z[1]) and np.isnan(z[3]) and np.isnan(z[4])
    slope = 1.0 / np.linspace(0.5, 0.6, 8, dtype=np.float32)[None, :].repeat(8, axis=0)  # inverse depth affine in x
    assert _depth_at(slope, np.array([[2.5, 3.0]]))[0] == pytest.approx(1.0 / 0.5357142857, rel=1e-5)


def test_the_previous_frame_s_points_are_lifted_by_its_depth_and_carried_by_the_flow() -> None:
    K = CAMERA.K
    depth = np.full((CAMERA.height, CAMERA.width), 2.0)
    depth[:, :40] = 0.0  # no depth on the left: no points there
    T_w_prev = np.eye(4)
    T_w_prev[:3, 3] = (0.3, -0.1, 0.05)
    T_prev_cur = np.eye(4)
    T_prev_cur[:3, :3] = Rotation.from_rotvec([0.0, np.deg2rad(1.5), 0.0]).as_matrix()
    T_prev_cur[:3, 3] = (0.02, 0.0, 0.01)
    flow = exact_flow_pair(depth, depth, K, T_prev_cur)  # a wall 2 m ahead of both frames
    flow.backward_hw2[:, -60:] += 3.0  # the backward flow disagrees where the right of the wall lands
    X_w, uv = previous_frame_points(T_w_prev, depth, flow, K)
    assert len(X_w) > 100
    T_cur_w = se3_inverse(T_w_prev @ T_prev_cur)
    X_cur = X_w @ T_cur_w[:3, :3].T + T_cur_w[:3, 3]
    proj = (X_cur @ K.T)[:, :2] / (X_cur @ K.T)[:, 2:]
    assert np.abs(proj - uv).max() < 0.05  # where the flow carried them is where the pose puts them
    X_prev = X_w - T_w_prev[:3, 3]
    px_prev = (X_prev @ K.T)[:, :2] / (X_prev @ K.T)[:, 2:]
    assert px_prev[:, 0].min() >= 40 and uv[:, 0].max() < CAMERA.width - 60 + 3.0


def test_the_previous_frame_s_points_steady_the_map_s_poses_on_a_turn() -> None:
    """On a hand-held turn with exact depth, the motion-only refinement on the map's points alone
    wanders along the rotation–translation ambiguity; with a share of the previous frame's points it
    errs less from frame to frame (``dfvo bench tracks``: 123 → 57 mm summed over 120 frames)."""
    scene = RoomScene(seed=0)
    poses = handheld_trajectory(24, "turn", seed=0)
    frames = [Frame(k, img, k / 30, depth_m=d) for k, (img, d) in enumerate(scene.render(CAMERA, T) for T in poses)]
    step_mm = {}
    for share in (0.0, 0.25):
        vo = VisualOdometry(CAMERA, DisFlow(), SensorDepth(), MAP.merged({"map": {"previous_frame_points": share}}))
        est = [r.T_w_cur for r in vo.run(frames)]
        steps = [(se3_inverse(poses[k - 1]) @ poses[k], se3_inverse(est[k - 1]) @ est[k]) for k in range(1, len(est))]
        errs = [np.linalg.norm((se3_inverse(true) @ got)[:3, 3]) for true, got in steps]
        step_mm[share] = 1e3 * float(np.sum(errs))
    assert step_mm[0.25] < 0.85 * step_mm[0.0], step_mm  # 32 against 43 mm when written
