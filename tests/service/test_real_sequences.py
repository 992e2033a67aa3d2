"""The issue's acceptance numbers on the shared real sequences (skipped without ../shared/data)."""

import json
from pathlib import Path

import numpy as np
import pytest

from service.cli import main
from service.io.trajectory import read_trajectory
from tests.conftest import shared

pytestmark = pytest.mark.shared_data  # every test here reads ../shared/data


def run(capsys: pytest.CaptureFixture[str], *args: str) -> dict[str, dict[str, float]]:
    capsys.readouterr()
    assert main(["run", *args, "--quiet", "--json"]) == 0
    out: dict[str, dict[str, float]] = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    return out


def test_kitti06_stereo_metric_scale(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    m = run(capsys, str(shared("kitti/06_f0000-0050")), "--depth", "stereo", "--out", str(tmp_path / "06.txt"))
    assert m["none"]["ate"] <= 0.5
    assert abs(m["7dof"]["scale"] - 1.0) < 0.01  # metric from stereo


def test_kitti07_gt_scale_rotations(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    seq = shared("kitti/07_f0000-0159")
    out = tmp_path / "07.txt"
    m = run(capsys, str(seq), "--depth", "none", "--gt-scale", str(seq / "poses.txt"), "--out", str(out))
    assert m["none"]["ate"] <= 0.75 and m["none"]["rpe_deg"] <= 0.045
    assert m["none"]["rpe_deg_max"] < 1.0  # no frame flips
    assert len(read_trajectory(out)) == 160


def test_tum_depth_files_and_distortion(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    m = run(
        capsys,
        str(shared("tum/fr1_xyz_f000-099")),
        "--depth",
        "files",
        "--format",
        "tum",
        "--out",
        str(tmp_path / "t.txt"),
    )
    assert m["6dof"]["ate"] <= 0.02


def test_euroc_static_reports_no_motion(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = shared("euroc/v1_01_easy_static_f00-29/mav0/cam0/data")
    intr = "458.654,457.296,367.215,248.375,-0.28340811,0.07395907,0.00019359,1.76187114e-05"
    out = tmp_path / "e.txt"
    capsys.readouterr()
    assert main(["run", str(data), "--intrinsics", intr, "--depth", "none", "--out", str(out), "--quiet"]) == 0
    xyz = np.array([e.T_w_c[:3, 3] for e in read_trajectory(out)])
    assert len(xyz) == 30 and float(np.linalg.norm(np.diff(xyz, axis=0), axis=1).sum()) <= 0.05
    assert "scale unknown" in capsys.readouterr().out  # never moved: nothing to triangulate
