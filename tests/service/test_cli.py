import json
from pathlib import Path

import pytest

from dfvo_core import DfvoConfig
from service.cli import main
from service.demo import render_demo_sequence
from service.io.trajectory import read_trajectory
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
    assert [d["frame"] for d in diag] == list(range(12)) and diag[0]["method"] == "initial"
    # every later frame was measured, and says which model gave its pose and why
    assert all(d["method"] in ("essential", "pnp", "essential_rotation") for d in diag[1:])
    assert all(d["reason"].startswith(f"{d['method']}: ") for d in diag)
    assert out.with_suffix(".png").stat().st_size > 10_000
    metrics = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert metrics["none"]["ate"] < 0.05  # a 10 m synthetic drive with stereo depth


def test_run_with_the_local_map_writes_the_adjusted_trajectory_too(
    demo_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "traj.txt"
    assert main(["run", str(demo_root), "--out", str(out), "--depth", "stereo", "--map", "--quiet", "--json"]) == 0
    online, refined = read_trajectory(out), read_trajectory(tmp_path / "traj.refined.txt")
    assert len(online) == len(refined) == 12
    diag = [json.loads(line) for line in out.with_name("traj.frames.jsonl").read_text().splitlines()]
    assert diag[0]["keyframe"] and sum(d["keyframe"] for d in diag) >= 3 and all(d["map_points"] for d in diag[1:])
    captured = capsys.readouterr()
    assert "local map:" in captured.out and "KB of checkpoint" in captured.out
    # the map's own arrays, and the keyframes kept to return to (each its working image, 640x192, and points)
    kept = min(sum(d["keyframe"] for d in diag), DfvoConfig().map.revisit.keyframes)
    assert 0 < max(d["map_bytes"] for d in diag) < 200_000 + kept * (640 * 192 + 5000)
    assert json.loads(captured.out.strip().splitlines()[-1])["none"]["ate"] < 0.05
    # --no-map over a configuration that turns it on: the front end alone
    config = tmp_path / "map.toml"
    config.write_text("[map]\nenabled = true\n")
    plain = tmp_path / "plain.txt"
    assert main(["run", str(demo_root), "--out", str(plain), "--depth", "stereo", "--config", str(config), "--no-map",
                 "--quiet"]) == 0  # fmt: skip
    assert not (tmp_path / "plain.refined.txt").exists() and "local map:" not in capsys.readouterr().out
    lines = plain.with_name("plain.frames.jsonl").read_text().splitlines()
    assert not any(json.loads(line)["keyframe"] for line in lines)


def test_demo_offline_tracks_in_process(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--offline", "--frames", "8", "--out", str(tmp_path / "demo"), "--quiet"]) == 0
    assert len(read_trajectory(tmp_path / "demo" / "trajectory.txt")) == 8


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
    assert "kitti-nc" in out and "open" in out and "dfvo-depth-open-v1.onnx" in out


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
    assert set(m) == {"t_err", "r_err", "ate", "rpe_m", "rpe_deg", "num_frames", "path_length_m", "ground_truth_poses",
                      "paired"}  # fmt: skip
    assert m["t_err"] is None and m["ate"] < 0.05 and m["num_frames"] == m["ground_truth_poses"] == 12


def test_errors_are_messages_not_tracebacks(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", str(tmp_path / "nothing"), "--out", str(tmp_path / "x.txt")]) == 2
    assert "dfvo: error:" in capsys.readouterr().err
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    assert main(["eval", "--gt", str(tmp_path / "bad.txt"), "--pred", str(tmp_path / "bad.txt")]) == 2


def test_bench_geometry_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "geometry", "--frames", "4", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["median_ms"] > 0 and report["reference_median_ms"] > 0 and report["num_points"] == 2000


@pytest.mark.shared_data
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



def test_run_errors_say_what_is_wrong(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "x.txt")
    assert main(["run", str(tmp_path / "missing"), "--out", out]) == 2
    assert capsys.readouterr().err.strip() == f"dfvo: error: {tmp_path / 'missing'} does not exist"
    (tmp_path / "clip.mp4").write_bytes(b"not a video at all")
    assert main(["run", str(tmp_path / "clip.mp4"), "--out", out, "--intrinsics", "80,80,48,32"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"dfvo: error: cannot read video {tmp_path / 'clip.mp4'}: Invalid data found when processing input"
    # every wrong --intrinsics is answered in argparse's words, naming the expected form
    expected = "expected fx,fy,cx,cy[,k1,k2,p1,p2,k3] (4 to 9 comma-separated numbers)"
    for bad, message in (
        ("a,b,c,d", f"{expected}, got 'a,b,c,d'"),
        ("1,2", f"{expected}, got 2 in '1,2'"),
        ("1,2,3,4,5,6,7,8,9,10", f"{expected}, got 10 in '1,2,3,4,5,6,7,8,9,10'"),
        ("0,1,2,3", "fx and fy must be positive, got '0,1,2,3'"),
    ):
        with pytest.raises(SystemExit) as exit_:
            main(["run", str(tmp_path), "--out", out, "--intrinsics", bad])
        assert exit_.value.code == 2
        assert capsys.readouterr().err.splitlines()[-1] == f"dfvo run: error: argument --intrinsics: {message}"


def test_every_option_has_help() -> None:
    import argparse

    from service.cli import build_parser

    def undocumented(parser: argparse.ArgumentParser, path: str) -> list[str]:
        found = []
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    found += undocumented(sub, f"{path} {name}")
            elif not action.help:
                found.append(f"{path} {'/'.join(action.option_strings) or action.dest}")
        return found

    assert undocumented(build_parser(), "dfvo") == []


def test_eval_reports_what_it_paired(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import numpy as np

    from service.io.trajectory import PoseEntry, TrajectoryFormat, write_trajectory

    poses = [np.eye(4) for _ in range(51)]
    for k, T in enumerate(poses):
        T[:3, 3] = [0.0, 0.0, 1.0 * k]
    gt, short, gapped = tmp_path / "gt.txt", tmp_path / "short.txt", tmp_path / "gapped.txt"
    write_trajectory(gt, [PoseEntry(float(k), T) for k, T in enumerate(poses)], TrajectoryFormat.KITTI)
    write_trajectory(short, [PoseEntry(float(k), poses[k]) for k in range(3)], TrajectoryFormat.KITTI)
    assert main(["eval", "--gt", str(gt), "--pred", str(short), "--json"]) == 0
    captured = capsys.readouterr()
    m = json.loads(captured.out)
    # the metrics and the path are those of the 3 paired frames, not of the whole ground truth
    assert m["num_frames"] == 3 and m["ground_truth_poses"] == 51 and m["path_length_m"] == pytest.approx(2.0)
    assert captured.err.strip() == (
        f"dfvo eval: warning: {short} holds 3 poses, the ground truth 51: the metrics cover frames 0–2 only "
        "(in a 12-column KITTI file line N is frame N: frames missing from it pair wrongly)"
    )
    # the indexed form pairs by frame index, gaps included
    kept = [0, 1, 2, 7, 8, 30]
    write_trajectory(gapped, [PoseEntry(float(k), poses[k]) for k in kept], TrajectoryFormat.KITTI_INDEXED)
    assert main(["eval", "--gt", str(gt), "--pred", str(gapped), "--json"]) == 0
    captured = capsys.readouterr()
    m = json.loads(captured.out)
    assert m["num_frames"] == 6 and m["ate"] == pytest.approx(0.0, abs=1e-9)
    assert m["path_length_m"] == pytest.approx(30.0)
    assert "the metrics cover frames 0–30, with gaps only" in captured.err
    # an estimate with frames the ground truth lacks is refused
    write_trajectory(gapped, [PoseEntry(float(k), poses[0]) for k in (0, 60)], TrajectoryFormat.KITTI_INDEXED)
    assert main(["eval", "--gt", str(gt), "--pred", str(gapped)]) == 2
    assert "1 of 2 poses in" in capsys.readouterr().err


def test_eval_file_errors_name_the_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import cv2
    import numpy as np

    png, text = tmp_path / "gt.png", tmp_path / "bad.txt"
    cv2.imwrite(str(png), np.zeros((8, 8), np.uint8))
    text.write_text("0 0 0\n1 0 x\n")
    assert main(["eval", "--gt", str(png), "--pred", str(text)]) == 2
    assert capsys.readouterr().err.strip() == (
        f"dfvo: error: {png} is not a trajectory file (byte 0 is not text): pass a KITTI or TUM pose file"
    )
    assert main(["eval", "--gt", str(text), "--pred", str(text)]) == 2
    assert capsys.readouterr().err.strip() == f"dfvo: error: {text}, line 1: 3 values is not a kitti pose " \
        "(KITTI: 12 or 13, TUM: 8)"
    text.write_text("1 0 x\n")
    assert main(["eval", "--gt", str(text), "--pred", str(text)]) == 2
    assert capsys.readouterr().err.strip() == f"dfvo: error: {text}, line 1: not a list of numbers"
    assert main(["eval", "--gt", str(tmp_path / "none.txt"), "--pred", str(text)]) == 2
    assert capsys.readouterr().err.strip() == f"dfvo: error: trajectory {tmp_path / 'none.txt'} does not exist"


def test_stream_reports_accuracy_and_keeps_frame_indices(
    demo_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    from service.demo import local_service

    seq = tmp_path / "seq"
    shutil.copytree(demo_root, seq)
    (seq / "image_0" / "000004.png").write_bytes(b"\x89PNG truncated")  # the service refuses this frame
    out = tmp_path / "streamed.txt"
    with local_service() as (url, _):
        code = main(["stream", str(seq), "--url", url, "--depth", "stereo", "--flow", "dis", "--out", str(out),
                     "--quiet"])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 1 and "frame 4: invalid_frame:" in captured.err
    # the sequence has ground truth: the accuracy of what the service answered is printed, as run does
    assert "align none: ATE" in captured.out and "align 6dof: ATE" in captured.out
    assert "over 11 frames" in captured.out
    # a KITTI file's line N is frame N: with frame 4 missing it is written with the frame indices
    assert "so " + str(out) + " is written as kitti-indexed" in captured.err
    assert [e.key for e in read_trajectory(out)] == [float(k) for k in range(12) if k != 4]
    assert main(["eval", "--gt", str(seq / "poses.txt"), "--pred", str(out), "--align", "6dof"]) == 0
    assert "11 poses paired by frame index" in capsys.readouterr().out


def test_stream_asks_the_service_for_the_map_or_not(
    demo_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``dfvo stream --map`` on stereo (where the service would decide off) keeps a map: keyframes in the
    answers; ``--no-map`` and the default keep none, with the same poses as each other."""
    from service.demo import local_service

    poses = {}
    with local_service() as (url, _):
        for flag in ("--map", "--no-map", None):
            out = tmp_path / f"{flag}.txt"
            args = ["stream", str(demo_root), "--url", url, "--depth", "stereo", "--flow", "dis", "--out", str(out),
                    "--quiet", *([flag] if flag else [])]  # fmt: skip
            assert main(args) == 0
            printed = capsys.readouterr().out
            assert ("local map:" in printed) == (flag == "--map"), printed
            poses[flag] = out.read_text()
    assert poses["--no-map"] == poses[None] != poses["--map"]


def test_run_writes_indexed_kitti_lines(demo_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "traj.txt"
    args = ["run", str(demo_root), "--out", str(out), "--depth", "stereo", "--map", "--quiet", "--format",
            "kitti-indexed"]  # fmt: skip
    assert main(args) == 0
    for path in (out, tmp_path / "traj.refined.txt"):
        lines = path.read_text().splitlines()
        assert [int(line.split()[0]) for line in lines] == list(range(12)) and len(lines[0].split()) == 13


def test_run_tracks_a_range_of_frames_with_their_indices(
    demo_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--frames 2:11:3`` tracks frames 2, 5, 8 (each with its own index, ground truth and stereo depth) and
    scores them against their own ground truth; the same frames as a prefix keep a plain KITTI file."""
    out = tmp_path / "part.txt"
    args = ["run", str(demo_root), "--out", str(out), "--depth", "stereo", "--quiet", "--json", "--frames", "2:11:3",
            "--format", "kitti-indexed"]  # fmt: skip
    assert main(args) == 0
    assert [int(line.split()[0]) for line in out.read_text().splitlines()] == [2, 5, 8]
    diag = [json.loads(line) for line in out.with_name("part.frames.jsonl").read_text().splitlines()]
    assert [d["frame"] for d in diag] == [2, 5, 8] and diag[0]["method"] == "initial"
    assert all(d["method"] != "constant_motion" for d in diag[1:])  # each step of 3 frames is measured
    metrics = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert metrics["none"]["num_frames"] == 3 and metrics["none"]["ate"] < 0.05
    prefix = tmp_path / "prefix.txt"
    assert main(["run", str(demo_root), "--out", str(prefix), "--depth", "stereo", "--quiet", "--frames", ":6"]) == 0
    assert len(read_trajectory(prefix)) == 6


def test_a_frame_range_that_cannot_be_tracked_or_written_is_an_error(
    demo_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = str(tmp_path / "x.txt")
    assert main(["run", str(demo_root), "--out", out, "--frames", "3:4", "--format", "tum"]) == 2
    assert capsys.readouterr().err.strip() == (
        f"dfvo: error: frames 3:4:1 leave 1 of 12 frames of {demo_root.name}; tracking needs two at least"
    )
    assert main(["run", str(demo_root), "--out", out, "--frames", "3:"]) == 2
    assert "a plain KITTI file's line N is frame N; use --format kitti-indexed or tum" in capsys.readouterr().err
    for bad in ("3", "a:b", "1:2:0", "-1:5", "1:2:3:4"):
        with pytest.raises(SystemExit) as exit_:
            main(["run", str(demo_root), "--out", out, "--frames", bad])
        assert exit_.value.code == 2
        assert capsys.readouterr().err.splitlines()[-1].startswith("dfvo run: error: argument --frames: ")
