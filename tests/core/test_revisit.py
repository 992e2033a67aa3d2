"""Returning to older keyframes (``dfvo_core.revisit``): what is kept, how it is bounded and restored, how
an older keyframe's points are found again, and that a camera coming back drifts less for it."""

from __future__ import annotations

import numpy as np
import pytest

from dfvo_core import DfvoConfig, Frame, OdometryState, StateError, VisualOdometry
from dfvo_core.local_map import MapState
from dfvo_core.revisit import KEPT_IMAGE_PREFIX, KeyframeArchive, find_revisit
from dfvo_core.revisit_config import RevisitConfig
from dfvo_core.se3 import se3_inverse
from dfvo_core.sources import DisFlow, SensorDepth
from dfvo_core.synthetic import RoomScene
from dfvo_core.tracks import seed_strength
from tests.conftest import CAMERA

CONFIG = RevisitConfig()
WINDOW_NONE = np.zeros(0, np.int64)


def _look(position: tuple[float, float, float], target: tuple[float, float, float] = (0.0, 0.3, 2.0)) -> np.ndarray:
    """Camera-to-world pose at ``position`` looking at ``target`` (y down, as the room's)."""
    p, t = np.asarray(position, float), np.asarray(target, float)
    z = (t - p) / np.linalg.norm(t - p)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = p
    return T


@pytest.fixture(scope="module")
def scene() -> RoomScene:
    return RoomScene(seed=1)


def test_kept_keyframes_are_bounded_restored_and_checked(scene: RoomScene) -> None:
    cfg = RevisitConfig(keyframes=3, points=100)
    archive = KeyframeArchive()
    poses = [_look((0.02 * k, -0.3, 0.4)) for k in range(5)]
    poses[2] = _look((0.021, -0.3, 0.4))  # nearly where keyframe 1 is: the most redundant
    for k, T in enumerate(poses[:4]):
        image, depth = scene.render(CAMERA, T)
        archive = archive.keep(k, T, image, depth, np.array([k]), cfg, seed_strength(image, depth))
    assert list(archive.frames_a) == [0, 2, 3]  # 1 and 2 nearly coincide: the older of the two left
    assert archive.image_ahw.shape == (3, CAMERA.height, CAMERA.width) and archive.px_an2.shape[1] == 100
    assert np.isfinite(archive.z_an).all() and (archive.z_an > 0).all()
    # the window's adjusted poses are followed; those outside it stay
    moved = poses[3].copy()
    moved[0, 3] += 0.01
    followed = archive.follow(np.array([3, 9]), np.stack([moved, np.eye(4)]))
    assert np.array_equal(followed.T_w_a44[2], moved) and np.array_equal(followed.T_w_a44[:2], archive.T_w_a44[:2])
    # part of the map's state: restored exactly, and a broken one is an error
    state = MapState(frames_k=np.array([3]), T_w_kf_k44=poses[3][None], T_prev_kf_k44=np.eye(4)[None],
                     obs_kp2=np.zeros((1, 0, 2), np.float32), depth_kp=np.zeros((1, 0), np.float32),
                     archive=archive)  # fmt: skip
    back = MapState.from_arrays(state.to_arrays())
    for name in ("frames_a", "T_w_a44", "image_ahw", "px_an2", "z_an"):
        assert np.array_equal(getattr(back.archive, name), getattr(archive, name), equal_nan=True)
    assert state.nbytes >= archive.nbytes > 3 * CAMERA.width * CAMERA.height
    arrays = state.to_arrays()
    del arrays["revisit_z_an"]
    with pytest.raises(StateError, match="incomplete"):
        MapState.from_arrays(arrays)
    arrays = {**state.to_arrays(), "revisit_z_an": archive.z_an[:2]}
    with pytest.raises(StateError, match="inconsistent"):
        MapState.from_arrays(arrays)
    # a checkpoint from before keyframes were kept has none
    old = {k: v for k, v in state.to_arrays().items() if not k.startswith("revisit_")}
    assert MapState.from_arrays(old).archive.empty


def test_each_kept_image_is_an_array_of_its_own_and_the_stacked_layout_still_reads(scene: RoomScene) -> None:
    """The kept images are stored one array per keyframe, named by its index (a store writes each once);
    a checkpoint with them stacked in one array (before) reads the same; a missing one is an error, and
    one of a keyframe no longer kept is ignored."""
    archive = KeyframeArchive()
    for k in range(3):
        T = _look((0.03 * k, -0.3, 0.4))
        image, depth = scene.render(CAMERA, T)
        archive = archive.keep(10 + k, T, image, depth, np.array([10 + k]), CONFIG, seed_strength(image, depth))
    arrays = archive.to_arrays()
    names = [f"{KEPT_IMAGE_PREFIX}{f}" for f in (10, 11, 12)]
    assert sorted(n for n in arrays if n.startswith(KEPT_IMAGE_PREFIX)) == names
    assert "revisit_image_ahw" not in arrays and all(arrays[n].shape == (CAMERA.height, CAMERA.width) for n in names)
    stacked = {k: v for k, v in arrays.items() if k not in names} | {"revisit_image_ahw": archive.image_ahw}
    extra = arrays | {f"{KEPT_IMAGE_PREFIX}7": archive.image_ahw[0]}
    for variant in (arrays, stacked, extra):
        back = KeyframeArchive.from_arrays(variant)
        assert np.array_equal(back.image_ahw, archive.image_ahw) and np.array_equal(back.frames_a, archive.frames_a)
    with pytest.raises(StateError, match=f"no image {names[1]}"):
        KeyframeArchive.from_arrays({k: v for k, v in arrays.items() if k != names[1]})
    with pytest.raises(StateError, match="inconsistent"):
        KeyframeArchive.from_arrays(arrays | {names[2]: archive.image_ahw[2, :-1]})


def test_an_older_keyframe_s_points_are_found_where_the_truth_puts_them(scene: RoomScene) -> None:
    T_a, T_cur = _look((0.0, -0.3, 0.4)), _look((0.06, -0.28, 0.43))
    image_a, depth_a = scene.render(CAMERA, T_a)
    image_cur, _ = scene.render(CAMERA, T_cur)
    archive = KeyframeArchive().keep(0, T_a, image_a, depth_a, WINDOW_NONE, CONFIG, seed_strength(image_a, depth_a))
    # the current pose as a drifted tracker has it: 1.5 cm and 0.5° off
    drift = np.eye(4)
    drift[:3, 3] = (0.015, 0.0, -0.005)
    drift[:3, :3] = _look((0, 0, 0), (0.0087, 0.0, 1.0))[:3, :3]
    found = find_revisit(archive, T_cur @ drift, image_cur, CAMERA.K, WINDOW_NONE, CONFIG)
    assert found is not None and found.frame == 0 and len(found.px_m2) > 0.6 * CONFIG.points
    X_a = np.column_stack([(found.px_m2 - CAMERA.K[:2, 2]) / np.diag(CAMERA.K)[:2], np.ones(len(found.px_m2))])
    T_cur_a = se3_inverse(T_cur) @ T_a
    X_cur = (X_a * found.z_m[:, None]) @ T_cur_a[:3, :3].T + T_cur_a[:3, 3]
    true_uv = (X_cur @ CAMERA.K.T)[:, :2] / X_cur[:, 2:]
    err = np.linalg.norm(found.uv_m2 - true_uv, axis=1)
    assert np.median(err) < 0.1 and np.percentile(err, 90) < 1.0, (np.median(err), np.percentile(err, 90))  # 0.07, 0.54
    # a keyframe still in the window, or one looking elsewhere, is not returned to
    assert find_revisit(archive, T_cur, image_cur, CAMERA.K, np.array([0]), CONFIG) is None
    away = _look((0.06, -0.28, 0.43), (1.5, 0.3, 2.0))  # ~35° to the side
    assert find_revisit(archive, away, image_cur, CAMERA.K, WINDOW_NONE, CONFIG) is None
    assert find_revisit(KeyframeArchive(), T_cur, image_cur, CAMERA.K, WINDOW_NONE, CONFIG) is None


def test_a_camera_coming_back_drifts_less_when_it_returns_to_its_keyframes(scene: RoomScene) -> None:
    """Out along the desk and back (40 frames, 30 cm; a window of 3 keyframes, so that the first ones have
    left it before the camera is back): the keyframes on the way back find the first ones again, and the
    last frames are nearer the truth than without them."""
    n = 40
    poses = [_look((0.3 * (1 - np.cos(2 * np.pi * k / (n - 1))) / 2, -0.3, 0.4)) for k in range(n)]
    frames = [Frame(k, img, k / 30, depth_m=d) for k, (img, d) in enumerate(scene.render(CAMERA, T) for T in poses)]
    gt = [se3_inverse(poses[0]) @ T for T in poses]
    end_err, revisited = {}, {}
    for enabled in (False, True):
        cfg = DfvoConfig().merged({"map": {"enabled": True, "window": 3, "revisit": {"enabled": enabled}}})
        vo = VisualOdometry(CAMERA, DisFlow(), SensorDepth(), cfg)
        state, results = OdometryState(), []
        for f in frames:
            state, r = vo.process(state, f)
            results.append(r)
        end_err[enabled] = float(np.mean([np.linalg.norm(r.T_w_cur[:3, 3] - g[:3, 3])
                                          for r, g in zip(results[-10:], gt[-10:], strict=True)]))  # fmt: skip
        revisited[enabled] = [r.revisited_keyframe for r in results if r.revisited_keyframe is not None]
    assert not revisited[False] and len(revisited[True]) >= 3 and min(revisited[True]) <= 3, revisited
    assert end_err[True] < 0.8 * end_err[False], end_err
