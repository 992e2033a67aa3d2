"""Hand-held motion in a synthetic room (exact depth and poses, DIS flow on the rendered images): the
model is chosen per frame by evidence, and the choice follows the depth's quality."""

from __future__ import annotations

import itertools
from functools import cache

import numpy as np
import pytest

from dfvo_core import DfvoConfig, Frame, FrameResult, Intrinsics, TrackingMethod, VisualOdometry
from dfvo_core.config import PnPConfig
from dfvo_core.correspondences import select_correspondences
from dfvo_core.evaluation import Alignment, evaluate_odometry
from dfvo_core.evidence import score_motions
from dfvo_core.pnp import pose_from_pnp
from dfvo_core.se3 import so3_angle_deg
from dfvo_core.sources.dis_flow import DisFlow
from dfvo_core.sources.file_depth import SensorDepth
from dfvo_core.synthetic import HANDHELD_MOTIONS, RoomScene, exact_flow_pair, handheld_trajectory, room_views

CAMERA = Intrinsics(262.5, 262.5, 159.5, 119.5, 320, 240)  # a Kinect-like camera at half resolution
FRAMES = 40


@cache
def _rendered(motion: str) -> tuple[list[np.ndarray], list[tuple[np.ndarray, np.ndarray]]]:
    poses = handheld_trajectory(FRAMES, motion, seed=1)
    scene = RoomScene(1)
    return poses, [scene.render(CAMERA, T) for T in poses]


def _track(motion: str, mode: str = "hybrid", depth_error: float = 0.0) -> tuple[list[FrameResult], float, float]:
    """Results, ATE 6-DoF (m) and path (m); ``depth_error``: a smooth multiplicative error field of this
    amplitude on every depth map (what a depth network's error looks like), else exact depth."""
    poses, renders = _rendered(motion)
    ys, xs = np.mgrid[0 : CAMERA.height, 0 : CAMERA.width]
    field = 1.0 + depth_error * np.sin(xs / 150.0 + 0.3) * np.cos(ys / 110.0)
    frames = [Frame(k, grey, k / 30.0, depth_m=depth * field) for k, (grey, depth) in enumerate(renders)]
    config = DfvoConfig().merged({"tracking": {"mode": mode}})
    results = list(VisualOdometry(CAMERA, DisFlow(), SensorDepth(), config).run(frames))
    gt = {float(k): np.linalg.inv(poses[0]) @ T for k, T in enumerate(poses)}
    m = evaluate_odometry(gt, {float(r.frame_index): r.T_w_cur for r in results}, Alignment.SIX_DOF)
    return results, m.ate, m.path_length_m


def test_room_scene_and_handheld_trajectories() -> None:
    for motion in HANDHELD_MOTIONS:
        poses, renders = _rendered(motion)
        depth = np.concatenate([d.ravel() for _, d in renders])
        assert depth.min() > 0.4 and depth.max() < 6.0  # room scale
        assert all(g.std() > 20 for g, _ in renders)  # textured
        steps = [np.linalg.inv(a) @ b for a, b in itertools.pairwise(poses)]
        mm = np.median([1000 * np.linalg.norm(T[:3, 3]) for T in steps])
        deg = np.median([so3_angle_deg(T[:3, :3]) for T in steps])
        if motion == "turn":  # rotation-dominant: ~1° and a few mm per frame
            assert deg > 0.5 and mm < 4.0
        elif motion == "fast-turn":  # the same at 2.2×: 2–4°/frame, as TUM fr1/rpy's fastest
            assert 1.5 < deg < 4.0 and mm < 10.0
        else:
            assert 5.0 < mm < 25.0
    with pytest.raises(ValueError):
        handheld_trajectory(3, "cartwheel")


def test_room_views_are_inside_the_room_and_varied() -> None:
    """The depth training's hand-held views: inside the walls, room-scale depth, many directions, seeded."""
    poses = room_views(24, seed=5)
    assert all(np.array_equal(a, b) for a, b in zip(poses, room_views(24, seed=5), strict=True))
    assert all((T[:3, 3] > RoomScene.lo + 0.5).all() and (T[:3, 3] < RoomScene.hi - 0.5).all() for T in poses)
    yaw = np.degrees(np.arctan2([T[0, 2] for T in poses], [T[2, 2] for T in poses]))
    assert np.ptp(yaw) > 180  # all round, not only towards the table
    scene = RoomScene(seed=5)
    camera = Intrinsics(fx=200.0, fy=200.0, cx=80.0, cy=64.0, width=160, height=128)
    for T in poses[:6]:
        grey, depth = scene.render(camera, T)
        assert depth.min() > 0.05 and depth.max() < 8.0 and grey.std() > 10


def test_rotation_dominant_motion_never_takes_a_translation_direction_from_e() -> None:
    """E alone folds the trajectory (its direction is noise at ~1°/frame and a few mm); auto takes the
    pose from the depth on every frame and stays within 1 cm."""
    auto, ate_auto, path = _track("turn")
    _, ate_essential, _ = _track("turn", "essential")
    assert ate_auto <= max(0.02 * path, 0.01)
    assert ate_essential > 5 * ate_auto
    assert all(r.method is not TrackingMethod.ESSENTIAL for r in auto[1:])
    for r in auto[1:]:  # every frame says why its model won
        assert r.reason is not None and r.method.value in r.reason


def test_a_sweep_is_tracked_within_the_bound_and_as_well_as_the_better_fixed_mode() -> None:
    auto, ate_auto, path = _track("sweep")
    best_fixed = min(_track("sweep", mode)[1] for mode in ("essential", "pnp"))
    assert ate_auto <= max(0.02 * path, 0.01) and ate_auto <= 1.05 * best_fixed
    assert all(r.evidence_cost is not None for r in auto[1:] if "cost" in (r.reason or ""))


def test_noisy_depth_leaves_the_choice_to_the_flow() -> None:
    """One frame of exact flow: PnP fitted on depth with 15 % per-point noise against the true motion
    (what E+scale gives here). The noisy depth's residuals are measured in its own, large σ, so the flow
    decides and the true motion wins; with exact depth both are right and cost the same."""
    poses, renders = _rendered("sweep")
    (_, depth_ref), (_, depth_cur) = renders[10], renders[11]
    T_true = np.linalg.inv(poses[10]) @ poses[11]
    flow = exact_flow_pair(depth_ref, depth_cur, CAMERA.K, T_true)
    corr = select_correspondences(flow, DfvoConfig().keypoints).correspondences
    noisy = depth_ref * np.random.default_rng(0).uniform(0.85, 1.15, depth_ref.shape).astype(np.float32)
    pnp = pose_from_pnp(corr, noisy, CAMERA.K, PnPConfig(reprojection_px=3.0), np.random.default_rng(0))
    assert pnp.T_ref_cur is not None
    scores = score_motions({"true": T_true, "pnp": pnp.T_ref_cur}, corr, noisy, depth_cur * 1.0, CAMERA.K)
    assert scores["true"].cost < scores["pnp"].cost
    assert scores["true"].flow_px < 1e-3 < scores["pnp"].flow_px
    exact = score_motions({"true": T_true}, corr, depth_ref, depth_cur, CAMERA.K)
    assert exact["true"].cost < 1e-3 and exact["true"].depth_px < 1e-2
