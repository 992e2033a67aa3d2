import json
from pathlib import Path

import pytest

from service.cli import main
from service.demo import render_demo_sequence
from service.trajectory_io import read_trajectory
from tests.conftest import shared


@pytest.fixture(scope="module")
def demo_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return render_demo_sequence(tmp_path_factory.mktemp("cli") / "seq", frames=12)


def test_run_writes_every_pose_diagnostics_and_plot(
    demo_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "traj.txt"
    assert main(["run", str(demo_root), "--out", str(out), "--depth", "stereo", "--quiet", "--json"]) == 0
    poses = read_trajectory(out)
    assert len(poses) == 12
    diag = [json.loads(line) for line in out.with_name("traj.frames.jsonl").read_text().splitlines()]
    assert [d["frame"] for d in diag] == list(range(12)) and diag[1]["method"] == "essential"
    assert out.with_suffix(".png").stat().st_size > 10_000
    metrics = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert metrics["none"]["ate"] < 0.05  # a 10 m synthetic drive with stereo depth


def test_run_defaults_to_the_shipped_depth_network(
    demo_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "default.txt"
    assert main(["run", str(demo_root), "--out", str(out), "--quiet"]) == 0
    captured = capsys.readouterr()
    assert "depth model, flow dis" in captured.err and "scale metric" in captured.out
    assert main(["run", str(demo_root), "--out", str(out), "--model-set", "nope", "--quiet"]) == 2
    assert "unknown model set 'nope'" in capsys.readouterr().err


def test_models_list_names_the_sets(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["models", "list"]) == 0
    out = capsys.readouterr().out
    assert "default" in out and "dfvo-depth-s-v1.onnx" in out and "DIS" in out


def test_run_tum_format_and_eval_round_trip(
    demo_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "traj_tum.txt"
    assert main(["run", str(demo_root), "--out", str(out), "--format", "tum", "--depth", "none", "--quiet"]) == 0
    assert len(read_trajectory(out)) == 12 and read_trajectory(out)[3].timestamp == pytest.approx(0.3)
    capsys.readouterr()
    kitti = tmp_path / "k.txt"
    main(["run", str(demo_root), "--out", str(kitti), "--depth", "stereo", "--quiet"])
    capsys.readouterr()
    assert main(["eval", "--gt", str(demo_root / "poses.txt"), "--pred", str(kitti), "--json", "--align", "6dof"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert set(m) == {"t_err", "r_err", "ate", "rpe_m", "rpe_deg"} and m["t_err"] is None and m["ate"] < 0.05


def test_errors_are_messages_not_tracebacks(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", str(tmp_path / "nothing"), "--out", str(tmp_path / "x.txt")]) == 2
    assert "dfvo: error:" in capsys.readouterr().err
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    assert main(["eval", "--gt", str(tmp_path / "bad.txt"), "--pred", str(tmp_path / "bad.txt")]) == 2


def test_bench_geometry_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "geometry", "--frames", "4", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["median_ms"] > 0 and report["reference_median_ms"] > 0 and report["num_points"] == 2000


def test_eval_reproduces_expected_json(capsys: pytest.CaptureFixture[str]) -> None:
    base = shared("eval/kitti_odom_examples")
    gt_dir = shared("kitti/gt_poses")
    expected = json.loads((base / "expected.json").read_text())
    for example in ("example_0", "example_1"):
        for seq in ("09", "10"):
            args = ["eval", "--gt", str(gt_dir / f"{seq}.txt"), "--pred", str(base / example / f"{seq}.txt")]
            assert main([*args, "--align", expected[example]["align"], "--json"]) == 0
            got = json.loads(capsys.readouterr().out)
            for key, value in expected[example][seq].items():
                assert got[key] == pytest.approx(value, rel=1e-6)


def test_pooled_run_gives_the_same_trajectory(demo_root: Path, tmp_path: Path) -> None:
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    assert main(["run", str(demo_root), "--out", str(a), "--quiet"]) == 0
    assert main(["run", str(demo_root), "--out", str(b), "--quiet", "--workers", "2"]) == 0
    assert a.read_text() == b.read_text()


def test_demo_runs_through_the_service(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--out", str(tmp_path), "--frames", "8", "--quiet"]) == 0
    out = capsys.readouterr()
    assert "service up at http://127.0.0.1:" in out.err and "align none: ATE" in out.out
    assert len(read_trajectory(tmp_path / "trajectory.txt")) == 8 and (tmp_path / "trajectory.png").is_file()
