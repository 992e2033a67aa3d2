import cv2
import numpy as np
import pytest

from dfvo_core import ConfigError, Intrinsics, InvalidInputError, Undistorter


def test_rescale_follows_cv2_resize_pixel_centres() -> None:
    cam = Intrinsics(707.0912, 707.0912, 601.8873, 183.1104, 1226, 370)
    small = cam.scaled_to(640, 192)
    assert small.fx == pytest.approx(707.0912 * 640 / 1226)
    assert small.fy == pytest.approx(707.0912 * 192 / 370)
    # a pixel centre x maps to (x + 0.5)·s − 0.5; the principal point must move the same way
    assert small.cx == pytest.approx((601.8873 + 0.5) * 640 / 1226 - 0.5)
    # round trip
    back = small.scaled_to(1226, 370)
    assert back.cx == pytest.approx(cam.cx) and back.fy == pytest.approx(cam.fy)


def test_resize_moves_a_dot_as_the_rescaled_camera_predicts() -> None:
    img = np.zeros((370, 1226), np.float32)
    img[180:187, 600:607] = 1.0  # a blob centred at (603, 183)
    small = cv2.resize(img, (640, 192), interpolation=cv2.INTER_AREA)
    _ys, xs = np.mgrid[0:192, 0:640]
    cx = (small * xs).sum() / small.sum()
    cam = Intrinsics(1.0, 1.0, 603.0, 183.0, 1226, 370).scaled_to(640, 192)
    assert cx == pytest.approx(cam.cx, abs=0.02)


def test_from_values_and_validation() -> None:
    cam = Intrinsics.from_values([500, 500, 320, 240, -0.1, 0.01], 640, 480)
    assert cam.distortion == (-0.1, 0.01, 0.0, 0.0, 0.0) and cam.is_distorted
    with pytest.raises(ConfigError):
        Intrinsics(-1, 500, 320, 240, 640, 480)
    with pytest.raises(ConfigError):
        Intrinsics(500, 500, float("nan"), 240, 640, 480)
    with pytest.raises(ConfigError):
        Intrinsics.from_values([1, 2, 3], 640, 480)


def test_undistorter_straightens_a_distorted_point() -> None:
    cam = Intrinsics.from_values([400, 400, 320, 240, -0.3, 0.1], 640, 480)
    und = Undistorter(cam)
    ideal = np.array([[[100.0, 80.0]]])
    # where the lens puts that ideal point
    pt3 = cv2.undistortPoints(ideal, cam.K, None)
    distorted, _ = cv2.projectPoints(
        np.array([[pt3[0, 0, 0], pt3[0, 0, 1], 1.0]]),
        np.zeros(3),
        np.zeros(3),
        cam.K,
        np.array(cam.distortion),
    )
    img = np.zeros((480, 640), np.uint8)
    x, y = np.round(distorted.ravel()).astype(int)
    cv2.circle(img, (int(x), int(y)), 3, 255, -1)
    out = und.image(img).astype(float)
    ys, xs = np.mgrid[0:480, 0:640]
    assert (out * xs).sum() / out.sum() == pytest.approx(100.0, abs=1.0)
    assert (out * ys).sum() / out.sum() == pytest.approx(80.0, abs=1.0)
    with pytest.raises(InvalidInputError):
        und.image(np.zeros((10, 10), np.uint8))
