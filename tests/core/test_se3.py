import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dfvo_core.se3 import check_se3, is_se3, relative_se3, se3_from_rt, se3_inverse, so3_angle_deg


def random_se3(rng: np.random.Generator) -> np.ndarray:
    return se3_from_rt(Rotation.random(random_state=rng.integers(1 << 31)).as_matrix(), rng.normal(size=3))


def test_inverse_and_relative_invariants() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = random_se3(rng), random_se3(rng)
        assert np.allclose(se3_inverse(a) @ a, np.eye(4))
        assert np.allclose(a @ relative_se3(a, b), b)
        assert is_se3(relative_se3(a, b))


def test_angle() -> None:
    R = Rotation.from_rotvec([0, 0, np.radians(30)]).as_matrix()
    assert so3_angle_deg(R) == pytest.approx(30.0)
    assert so3_angle_deg(np.eye(3)) == 0.0


def test_check_rejects_non_rigid() -> None:
    bad = np.eye(4)
    bad[0, 0] = 2.0
    assert not is_se3(bad)
    assert not is_se3(np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="T_w_c"):
        check_se3(bad, "T_w_c")
