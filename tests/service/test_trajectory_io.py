import io

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dfvo_core import InvalidInputError
from dfvo_core.se3 import se3_from_rt
from service.io.trajectory import PoseEntry, TrajectoryFormat, read_trajectory, write_trajectory


def poses(n: int = 5) -> list[PoseEntry]:
    rng = np.random.default_rng(0)
    return [
        PoseEntry(
            float(i),
            se3_from_rt(Rotation.random(random_state=i).as_matrix(), rng.normal(size=3)),
            100.0 + 0.1 * i,
        )
        for i in range(n)
    ]


@pytest.mark.parametrize("fmt", list(TrajectoryFormat))
def test_round_trip(fmt: TrajectoryFormat) -> None:
    buf = io.StringIO()
    write_trajectory(buf, poses(), fmt)
    back = read_trajectory(buf.getvalue(), fmt)
    assert len(back) == 5
    for a, b in zip(poses(), back, strict=True):
        assert np.allclose(a.T_w_c, b.T_w_c, atol=1e-8)
        if fmt is TrajectoryFormat.TUM:
            assert b.timestamp == pytest.approx(a.timestamp)
    lines = buf.getvalue().splitlines()
    assert len(lines[0].split()) == {TrajectoryFormat.KITTI: 12, TrajectoryFormat.KITTI_INDEXED: 13}.get(fmt, 8)
    if fmt is TrajectoryFormat.KITTI_INDEXED:
        assert [e.key for e in back] == [e.key for e in poses()]


def test_kitti_13_column_form_keeps_frame_indices() -> None:
    text = "2 1 0 0 0 0 1 0 0 0 0 1 0\n5 1 0 0 1 0 1 0 0 0 0 1 0\n"
    back = read_trajectory(text)
    assert [e.key for e in back] == [2.0, 5.0] and back[1].T_w_c[0, 3] == 1.0


def test_tum_comments_and_inference(tmp_path) -> None:  # type: ignore[no-untyped-def]
    p = tmp_path / "t.txt"
    p.write_text("# timestamp tx ty tz qx qy qz qw\n1.0 0 0 0 0 0 0 1\n2.0 1 2 3 0 0 0.7071068 0.7071068\n")
    back = read_trajectory(p)
    assert back[1].timestamp == 2.0 and np.allclose(back[1].T_w_c[:3, 3], [1, 2, 3])
    assert np.allclose(back[1].T_w_c[:3, :3], Rotation.from_euler("z", 90, degrees=True).as_matrix(), atol=1e-6)


@pytest.mark.parametrize("text", ["1 2 3\n", "a b c d e f g h\n", "", "1 0 0 0 0 0 0 0\n", "nan " * 12 + "\n"])
def test_bad_files_are_clear_errors(text: str) -> None:
    with pytest.raises(InvalidInputError):
        read_trajectory(text if text else "\n# only a comment\n")


def test_frame_gaps() -> None:
    from service.io.trajectory import frame_gaps

    assert frame_gaps([0, 1, 2]) == []
    assert frame_gaps([0, 1, 4, 5, 9]) == [(2, 3), (6, 8)]
    assert frame_gaps([3, 4]) == [(0, 2)]  # a KITTI file starts at frame 0
    assert frame_gaps([]) == []
