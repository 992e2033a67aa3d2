"""``dfvo bench tracks``: the map's track error against exact ground truth, and the frame-to-frame errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dfvo_core.local_map import MapState
from dfvo_core.se3 import se3_from_rt, se3_inverse
from service.bench.tracks import bench_tracks, map_residuals_px, track_errors_px
from service.cli import main

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])


def _state(T_w_kf: list[np.ndarray], obs_kp2: np.ndarray, uv_p2: np.ndarray) -> MapState:
    k, p = obs_kp2.shape[:2]
    return MapState(np.array([0, 3][:k], np.int64), np.stack(T_w_kf), np.stack([np.eye(4)] * k), T_w_kf[-1],
                    np.zeros((p, 3)), obs_kp2.astype(np.float32), np.ones((k, p), np.float32), uv_p2)  # fmt: skip


def test_track_errors_are_measured_from_each_point_s_newest_keyframe() -> None:
    depth = np.full((480, 640), 2.0)  # a wall 2 m ahead of every keyframe
    c, s = np.cos(np.radians(2.0)), np.sin(np.radians(2.0))
    T_w_kf3 = se3_from_rt(np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]), np.array([0.05, 0.0, 0.0]))
    T_w_cur = T_w_kf3 @ se3_from_rt(np.eye(3), np.array([0.02, -0.01, 0.0]))
    gt = {0: np.eye(4), 3: T_w_kf3, 5: T_w_cur}
    px = np.array([[100.0, 100.0], [320.0, 240.0], [500.0, 300.0]])
    # where the ground truth puts the pixels of keyframe 3 in frame 5 (the wall is 2 m ahead of it)
    X_kf = (np.column_stack([px, np.ones(3)]) @ np.linalg.inv(K).T) * 2.0
    T_cur_kf = se3_inverse(T_w_cur) @ T_w_kf3
    X = X_kf @ T_cur_kf[:3, :3].T + T_cur_kf[:3, 3]
    truth = (X @ K.T)[:, :2] / (X @ K.T)[:, 2:]
    obs = np.stack([px + 40.0, px])  # keyframe 0 saw them elsewhere: only the newest observation counts
    obs[1, 2] = np.nan  # point 2: not in keyframe 3, so measured from keyframe 0
    uv = truth + np.array([[0.0, 0.0], [1.5, 0.0], [0.0, 0.0]])
    found = track_errors_px(_state([np.eye(4), T_w_kf3], obs, uv), K, {0: depth, 3: depth}, gt, 5)
    assert found is not None
    hops, err = found
    assert hops == 2
    assert np.allclose(err[:2], [0.0, 1.5], atol=1e-9)  # keyframe 3's points: exact, and 1.5 px off
    assert err[2] > 1.0  # point 2's truth comes from keyframe 0 (identity pose, 40 px elsewhere): off
    lost = uv.copy()
    lost[:] = np.nan
    assert track_errors_px(_state([np.eye(4), T_w_kf3], obs, lost), K, {0: depth, 3: depth}, gt, 5) is None


def test_the_bench_tracks_a_short_scene_with_and_without_the_map(tmp_path: Path) -> None:
    r = bench_tracks(["turn"], tmp_path, frames=12)
    scene = r["scenes"]["synthetic/handheld-turn"]
    assert scene["frames"] == 12 and scene["keyframes"] >= 1
    for run in ("front_end", "map"):  # exact depth and DIS on a rendered room: both within a few mm a frame
        assert 0.0 <= scene[run]["step_rot_deg_p50"] < 0.1 and scene[run]["step_trans_mm_p50"] < 5.0
        assert scene[run]["step_trans_mm_sum"] >= scene[run]["step_trans_mm_p50"]
    tracks = scene["map"]["tracks"]
    assert tracks and all(t["tracks"] > 0 and 0.0 <= t["error_px_p50"] <= t["error_px_p90"] < 2.0
                          for t in tracks.values())  # fmt: skip
    assert tracks[min(tracks)]["frames_since_keyframe"] == 1
    assert 0.0 <= scene["map"]["points_residual_px_p50"] < 2.0
    assert 0.0 <= scene["map"]["points_residual_truth_pose_px_p50"] < 2.0


def test_the_drive_is_scored_from_keyframe_to_keyframe(tmp_path: Path) -> None:
    """On the synthetic drive (exact depth to 256 m in its PNGs) nearly every frame is a keyframe: its
    tracks are scored at each keyframe from the keyframe before."""
    from service.io.datasets import open_sequence
    from service.io.street import STREET_CAMERA, render_street_sequence

    seq = open_sequence(render_street_sequence(tmp_path / "synthetic/street", 4))
    assert seq.depth_scale == 256.0 and seq.camera.K.tolist() == STREET_CAMERA.K.tolist()
    depth = next(iter(seq.frames(depth=True))).depth_m
    assert depth is not None and 20.0 < float(np.nanmax(depth)) <= 256.0  # metres beyond a TUM PNG's 13 m
    r = bench_tracks(["street"], tmp_path, frames=8)
    scene = r["scenes"]["synthetic/street"]
    assert scene["frames"] == 8 and scene["keyframes"] >= 6
    hops = scene["map"]["keyframe_tracks"]
    assert hops["1"]["frames_between"] == 1 and hops["1"]["tracks"] > 100
    assert 0.0 <= hops["1"]["error_px_p50"] <= hops["1"]["error_px_p90"] < 2.0
    for run in ("front_end", "map"):  # 0.8 m a frame, exact depth: within a few cm and a tenth of a degree
        assert scene[run]["step_rot_deg_p50"] < 0.1 and scene[run]["step_trans_mm_p50"] < 30.0


def test_an_unknown_motion_is_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["bench", "tracks", "--only", "turn,spin"])
    assert "unknown motion spin; choose from orbit, turn, sweep, fast-turn, street" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown motion spin"):
        bench_tracks(["spin"])


def test_map_residuals_compare_the_map_s_pose_with_the_one_ground_truth_implies() -> None:
    rng = np.random.default_rng(3)
    X_w = np.column_stack([rng.uniform(-1, 1, 40), rng.uniform(-0.5, 0.5, 40), rng.uniform(2, 4, 40)])
    T_w_kf = se3_from_rt(np.eye(3), np.array([0.1, 0.0, 0.0]))  # the keyframe as the map has it
    gt = {0: np.eye(4), 3: T_w_kf, 5: T_w_kf @ se3_from_rt(np.eye(3), np.array([0.03, 0.0, 0.01]))}
    T_c_w = se3_inverse(gt[5])
    proj = (X_w @ T_c_w[:3, :3].T + T_c_w[:3, 3]) @ K.T
    uv = proj[:, :2] / proj[:, 2:]
    state = MapState(np.array([0, 3], np.int64), np.stack([np.eye(4), T_w_kf]), np.stack([np.eye(4)] * 2), T_w_kf,
                     X_w, np.zeros((2, 40, 2), np.float32), np.ones((2, 40), np.float32), uv)  # fmt: skip
    off = gt[5] @ se3_from_rt(np.eye(3), np.array([0.01, 0.0, 0.0]))  # the map's pose 1 cm off
    found = map_residuals_px(state, K, off, gt, 5)
    assert found is not None
    under_map, under_truth = found
    assert under_truth < 1e-9 and under_map > 0.5
