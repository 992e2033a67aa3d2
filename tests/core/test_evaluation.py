import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dfvo_core.evaluation import Alignment, evaluate_odometry, umeyama_alignment
from dfvo_core.se3 import se3_from_rt
from service.io.trajectory import read_trajectory
from tests.conftest import shared


def straight_line(n: int, step: float = 1.0) -> dict[float, np.ndarray]:
    return {float(i): se3_from_rt(np.eye(3), [0.0, 0.0, i * step]) for i in range(n)}


def test_perfect_estimate_has_zero_error_and_segments_need_100_m() -> None:
    gt = straight_line(300)
    m = evaluate_odometry(gt, gt)
    assert m.ate == 0 and m.rpe_m == 0 and m.t_err == 0 and m.num_segments > 0
    short = straight_line(50)
    m = evaluate_odometry(short, short)
    assert m.t_err is None and m.r_err is None and m.num_segments == 0


def test_scale_error_shows_in_t_err_and_alignment_removes_it() -> None:
    gt = straight_line(300)
    pred = {k: se3_from_rt(np.eye(3), v[:3, 3] * 1.02) for k, v in gt.items()}
    m = evaluate_odometry(gt, pred)
    # a segment ends at the first frame *beyond* L (strict), here L + 1 m: 2 % · (L + 1)/L on average
    assert 2.0 < m.t_err < 2.02
    assert evaluate_odometry(gt, pred, Alignment.SCALE).ate < 1e-9
    assert evaluate_odometry(gt, pred, Alignment.SEVEN_DOF).ate < 1e-9


def test_umeyama_recovers_a_similarity() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, 50))
    R = Rotation.random(random_state=1).as_matrix()
    y = 2.5 * R @ x + np.array([[1.0], [2.0], [3.0]])
    R_est, t_est, c = umeyama_alignment(x, y, with_scale=True)
    assert np.allclose(R_est, R) and c == pytest.approx(2.5) and np.allclose(t_est, [1, 2, 3])


def test_six_dof_alignment_changes_only_ate() -> None:
    gt = straight_line(300)
    rng = np.random.default_rng(2)
    pred = {k: se3_from_rt(np.eye(3), v[:3, 3] + rng.normal(0, 0.3, 3)) for k, v in gt.items()}
    a, b = evaluate_odometry(gt, pred), evaluate_odometry(gt, pred, Alignment.SIX_DOF)
    assert a.t_err == pytest.approx(b.t_err) and a.rpe_m == pytest.approx(b.rpe_m) and b.ate <= a.ate


@pytest.mark.shared_data
def test_reproduces_the_papers_table_numbers() -> None:
    base = shared("eval/kitti_odom_examples")
    gt_dir = shared("kitti/gt_poses")
    expected = json.loads((base / "expected.json").read_text())
    checked = 0
    for example in ("example_0", "example_1"):
        align = Alignment(expected[example]["align"])
        for seq in ("09", "10"):
            gt = {e.key: e.T_w_c for e in read_trajectory(gt_dir / f"{seq}.txt")}
            pred = {e.key: e.T_w_c for e in read_trajectory(base / example / f"{seq}.txt")}
            m = evaluate_odometry(gt, pred, align).as_dict()
            for key in ("t_err", "r_err", "ate", "rpe_m", "rpe_deg"):
                assert m[key] == pytest.approx(expected[example][seq][key], rel=1e-6), (example, seq, key)
                checked += 1
    assert checked == 20
