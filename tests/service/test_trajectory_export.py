"""A session's trajectory as files: frames never sent cannot silently shift a KITTI file's pairing."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from dfvo_core.synthetic import StreetScene, street_trajectory
from service.api.app import create_app
from service.api.settings import Settings
from service.api.store import MemoryStore
from service.cli import main
from service.demo import DEMO_CAMERA
from service.io.trajectory import PoseEntry, TrajectoryFormat, read_trajectory, write_trajectory

CAMERA = {"fx": DEMO_CAMERA.fx, "fy": DEMO_CAMERA.fy, "cx": DEMO_CAMERA.cx, "cy": DEMO_CAMERA.cy,
          "width": DEMO_CAMERA.width, "height": DEMO_CAMERA.height}  # fmt: skip
SENT = [0, 1, 2, 5, 6]  # frames 3 and 4 never reach the service


@pytest.fixture(scope="module")
def gapped_session() -> Iterator[tuple[TestClient, str, list[np.ndarray]]]:
    scene = StreetScene(seed=5)
    poses = street_trajectory(7, step_m=0.8, seed=5)
    client = TestClient(create_app(Settings(), MemoryStore()))
    client.__enter__()
    sid = client.post("/sessions", json={"camera": CAMERA, "depth": "none"}).json()["id"]
    for k in SENT:
        png = cv2.imencode(".png", scene.render(DEMO_CAMERA, poses[k])[0])[1].tobytes()
        r = client.post(f"/sessions/{sid}/frames", params={"frame_index": k}, content=png,
                        headers={"content-type": "image/png"})  # fmt: skip
        assert r.status_code == 200, r.text
    yield client, sid, poses
    client.__exit__(None, None, None)


def test_plain_kitti_of_a_gapped_session_is_refused(gapped_session: tuple[TestClient, str, list[np.ndarray]]) -> None:
    client, sid, _ = gapped_session
    r = client.get(f"/sessions/{sid}/trajectory", params={"format": "kitti"})
    assert r.status_code == 409
    assert r.json() == {
        "error": "trajectory_has_gaps",
        "detail": "frames 3-4 were never sent, and a KITTI file's line N is frame N: ask format=kitti-indexed "
        "(the frame index, then the 12 numbers; dfvo eval pairs it by index) or format=tum",
    }


def test_indexed_and_tum_exports_keep_the_frame_indices(
    gapped_session: tuple[TestClient, str, list[np.ndarray]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    client, sid, poses = gapped_session
    answered = {r["frame_index"]: np.array(r["pose"]["T_w_c"]) for r in
                client.get(f"/sessions/{sid}/trajectory").json()}  # fmt: skip
    assert sorted(answered) == SENT
    gt = tmp_path / "gt.txt"
    write_trajectory(gt, [PoseEntry(float(k), T) for k, T in enumerate(poses)], TrajectoryFormat.KITTI)
    for fmt in ("kitti-indexed", "tum"):
        text = client.get(f"/sessions/{sid}/trajectory", params={"format": fmt}).text
        (tmp_path / f"{fmt}.txt").write_text(text)
        entries = read_trajectory(tmp_path / f"{fmt}.txt")
        keys = [e.key for e in entries] if fmt == "kitti-indexed" else [e.timestamp for e in entries]
        assert keys == [float(k) for k in SENT]
        for k, e in zip(SENT, entries, strict=True):
            assert np.allclose(e.T_w_c, answered[k], atol=1e-6)
        # dfvo eval pairs each pose with its own ground-truth frame (the estimate is monocular: 7-DoF)
        assert main(["eval", "--gt", str(gt), "--pred", str(tmp_path / f"{fmt}.txt"), "--align", "7dof"]) == 0
        out = capsys.readouterr()
        assert "5 poses paired by frame index" in out.out and "frames 0–6, with gaps only" in out.err


def test_a_session_says_which_sources_measure_it() -> None:
    with TestClient(create_app(Settings(), MemoryStore())) as client:
        default = client.post("/sessions", json={"camera": CAMERA}).json()
        assert (default["depth"], default["flow"]) == ("model", "model")
        assert (default["depth_source"], default["flow_source"]) == ("dfvo-depth-s-v1.onnx", "dis")
        stereo = client.post("/sessions", json={"camera": CAMERA, "depth": "stereo", "stereo_baseline_m": 0.5,
                                                "flow": "dis-fast"}).json()  # fmt: skip
        assert (stereo["depth_source"], stereo["flow_source"]) == ("stereo-sgbm", "dis-fast")
        both = client.post("/sessions", json={"camera": CAMERA, "model_set": "dfvo-s"}).json()
        assert both["flow_source"] == "dfvo-flow-s-v1.onnx"

