from pathlib import Path

import cv2
import numpy as np
import pytest

from service.demo import DEMO_CAMERA, render_demo_sequence
from service.io.datasets import DatasetError, open_sequence
from tests.conftest import shared


@pytest.fixture(scope="module")
def demo_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return render_demo_sequence(tmp_path_factory.mktemp("demo") / "seq", frames=6)


def test_kitti_folder_with_labelled_calib(demo_root: Path) -> None:
    seq = open_sequence(demo_root)
    assert seq.kind == "kitti" and len(seq) == 6 and seq.has_right
    assert seq.baseline_m == pytest.approx(0.54) and seq.camera.fx == pytest.approx(DEMO_CAMERA.fx)
    assert seq.ground_truth is not None and len(seq.ground_truth) == 6
    f = next(seq.frames(right=True))
    assert f.image.shape == (256, 832) and f.right_image is not None and f.timestamp == 0.0


def test_unlabelled_calib_and_corrupt_images(tmp_path: Path, demo_root: Path) -> None:
    import shutil

    root = tmp_path / "k"
    shutil.copytree(demo_root, root)
    rows = [line.split(":", 1)[1].strip() for line in (root / "calib.txt").read_text().splitlines()]
    (root / "calib.txt").write_text("\n".join(rows) + "\n")
    seq = open_sequence(root)
    assert seq.baseline_m == pytest.approx(0.54)
    (root / "image_0" / "000002.png").write_bytes(b"not a png")
    with pytest.raises(DatasetError, match="cannot decode"):
        list(seq.frames())


def test_tum_folder_with_depth_and_distortion(tmp_path: Path) -> None:
    (tmp_path / "rgb").mkdir()
    (tmp_path / "depth").mkdir()
    rgb, depth = [], []
    for i in range(3):
        t = 10.0 + i / 30
        cv2.imwrite(str(tmp_path / "rgb" / f"{t:.6f}.png"), np.full((48, 64, 3), 100, np.uint8))
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        if i != 1:  # frame 1 has no depth within 20 ms
            cv2.imwrite(str(tmp_path / "depth" / f"{t:.6f}.png"), np.full((48, 64), 5000, np.uint16))
            depth.append(f"{t + 0.005:.6f} depth/{t:.6f}.png")
    (tmp_path / "rgb.txt").write_text("# timestamp filename\n" + "\n".join(rgb) + "\n")
    (tmp_path / "depth.txt").write_text("\n".join(depth) + "\n")
    (tmp_path / "camera.txt").write_text("fx 50\nfy 50\ncx 32\ncy 24\ndist 0.1 0 0 0 0\n")
    seq = open_sequence(tmp_path)
    assert seq.kind == "tum" and seq.camera.distortion[0] == 0.1
    frames = list(seq.frames(depth=True))
    assert frames[0].depth_m is not None and float(frames[0].depth_m.mean()) == pytest.approx(1.0)
    assert frames[1].depth_m is None


def test_image_folder_and_video_need_intrinsics(tmp_path: Path) -> None:
    import av

    for i in range(4):
        cv2.imwrite(str(tmp_path / f"{i:03d}.png"), np.full((64, 96), 20 * i, np.uint8))
    with pytest.raises(DatasetError, match="--intrinsics"):
        open_sequence(tmp_path)
    seq = open_sequence(tmp_path, [80, 80, 48, 32])
    assert seq.kind == "folder" and len(seq) == 4
    video = tmp_path / "clip.mp4"
    with av.open(str(video), "w") as out:
        stream = out.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = 96, 64, "yuv420p"
        for i in range(5):
            frame = av.VideoFrame.from_ndarray(np.full((64, 96, 3), 40 * i, np.uint8), format="bgr24")
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    seq = open_sequence(video, [80, 80, 48, 32])
    frames = list(seq.frames())
    assert seq.kind == "video" and len(frames) == 5 and frames[0].image.shape == (64, 96, 3)
    assert frames[1].timestamp == pytest.approx(0.1)
    with pytest.raises(DatasetError):
        open_sequence(tmp_path / "missing")


@pytest.mark.shared_data
def test_shared_datasets_open() -> None:
    tum = open_sequence(shared("tum/fr1_xyz_f000-099"))
    assert len(tum) == 100 and tum.camera.is_distorted and tum.ground_truth and tum.has_depth
    euroc = open_sequence(shared("euroc/v1_01_easy_static_f00-29"))
    assert euroc.kind == "euroc" and len(euroc) == 30 and euroc.camera.fx == pytest.approx(458.654)
    assert euroc.ground_truth is not None and len(euroc.ground_truth) == 30
    k07 = open_sequence(shared("kitti/07_f0000-0159"))
    assert len(k07) == 160 and not k07.has_right and k07.specs[1].timestamp == pytest.approx(0.1038752)


def test_kitti_raw_drive(tmp_path: Path) -> None:
    drive = tmp_path / "2011_09_26_drive_0001_sync"
    for cam in ("image_02", "image_03"):
        (drive / cam / "data").mkdir(parents=True)
        for i in range(3):
            cv2.imwrite(str(drive / cam / "data" / f"{i:010d}.png"), np.full((40, 120), 50, np.uint8))
    (drive / "image_02" / "timestamps.txt").write_text(
        "2011-09-26 13:02:25.964389445\n2011-09-26 13:02:26.067700756\n2011-09-26 13:02:26.171011064\n"
    )
    (tmp_path / "calib_cam_to_cam.txt").write_text(
        "calib_time: 09-Jan-2012 13:57:47\n"
        "P_rect_02: 7.2e+02 0 6.0e+01 4.48e+01 0 7.2e+02 2.0e+01 2.16e-01 0 0 1 2.7e-03\n"
        "P_rect_03: 7.2e+02 0 6.0e+01 -3.39e+02 0 7.2e+02 2.0e+01 2.19e+00 0 0 1 2.7e-03\n"
    )
    seq = open_sequence(drive)
    assert seq.kind == "kitti_raw" and len(seq) == 3 and seq.has_right
    assert seq.baseline_m == pytest.approx((44.8 + 339) / 720)
    assert seq.specs[1].timestamp == pytest.approx(0.1033113, abs=1e-5)


def test_the_fast_turn_is_rendered_with_motion_blur(tmp_path: Path) -> None:
    """``synthetic/handheld-fast-turn``: each image is the mean of renders across 0.6 of a frame, its depth
    and ground truth those of the exposure's middle; it reads back as a TUM folder, and a changed exposure
    would re-render it (the folder's stamp names it)."""
    from dfvo_core import Intrinsics
    from dfvo_core.synthetic import RoomScene, handheld_trajectory
    from service.io.handheld import HANDHELD_EXPOSURE, render_handheld_sequence

    camera = Intrinsics(131.25, 131.25, 79.5, 59.5, 160, 120)
    root = render_handheld_sequence(tmp_path / "fast", "fast-turn", frames=4, camera=camera)
    assert "exposure 0.6 frames" in (root / "sequence.txt").read_text() and HANDHELD_EXPOSURE["fast-turn"] == 0.6
    seq = open_sequence(root)
    frames = list(seq.frames(depth=True))
    assert len(frames) == 4 and seq.ground_truth is not None
    dense = handheld_trajectory(4 * 8 + 8, "fast-turn", 0, 30.0 * 8)
    scene = RoomScene(0)
    for frame in frames[1:]:
        middle = dense[frame.index * 8 + 4]
        assert np.allclose(seq.ground_truth[frame.index], middle, atol=1e-5)
        sharp, depth = scene.render(camera, middle)
        assert frame.depth_m is not None and np.allclose(frame.depth_m, np.rint(depth * 5000) / 5000, atol=1e-4)
        energy = [float(np.mean(np.abs(cv2.Sobel(im.astype(np.float32), cv2.CV_32F, 1, 0))))
                  for im in (frame.image, sharp)]  # fmt: skip
        assert energy[0] < 0.9 * energy[1]  # blurred: less gradient than the sharp render at the same pose


def test_a_tum_folder_may_name_its_depth_scale_and_a_bad_one_is_a_clear_error(tmp_path: Path) -> None:
    from service.io.street import render_street_sequence

    root = render_street_sequence(tmp_path / "drive", 2)
    assert open_sequence(root).depth_scale == 256.0
    camera = (root / "camera.txt").read_text()
    (root / "camera.txt").write_text(camera.replace("depth_scale 256", "depth_scale 0"))
    with pytest.raises(DatasetError, match="depth_scale must be positive"):
        open_sequence(root)
    (root / "camera.txt").write_text("\n".join(line for line in camera.splitlines() if "depth_scale" not in line))
    assert open_sequence(root).depth_scale == 5000.0  # TUM's, when the folder names none
