import numpy as np
import pytest

from dfvo_core.config import (
    DepthOrigin,
    EssentialConfig,
    EssentialMethod,
    GricSigma,
    KeypointConfig,
    PnPConfig,
    PnPSolver,
    ScaleConfig,
    ScaleMethod,
)
from dfvo_core.correspondences import select_correspondences
from dfvo_core.essential import pose_from_essential
from dfvo_core.pnp import pose_from_pnp, pose_from_pnp_guided
from dfvo_core.rotation import rotation_from_bearings
from dfvo_core.scale import depth_pairs_for_scale, sample_depth_bilinear, scale_from_depth_ratio
from dfvo_core.se3 import relative_se3, so3_angle_deg
from dfvo_core.types import Correspondences
from tests.conftest import SyntheticSequence


def corr_of(street: SyntheticSequence, k: int) -> Correspondences:
    return select_correspondences(street.flow(k), KeypointConfig()).correspondences


@pytest.mark.parametrize(
    "config",
    [EssentialConfig(), EssentialConfig(method=EssentialMethod.USAC), EssentialConfig(homography_points=500)],
    ids=["magsac", "usac", "homography-on-500"],
)
def test_essential_recovers_exact_rotation_and_direction(street: SyntheticSequence, config: EssentialConfig) -> None:
    T = street.T_ref_cur(1)
    ess = pose_from_essential(corr_of(street, 1), street.camera.K, config, np.random.default_rng(0))
    assert ess.failure is None and ess.R_ref_cur is not None and ess.t_ref_cur is not None
    R_err = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3].T @ ess.R_ref_cur) - 1) / 2, -1, 1)))
    assert R_err < 1e-4
    t_dir = T[:3, 3] / np.linalg.norm(T[:3, 3])
    assert np.linalg.norm(ess.t_ref_cur - t_dir) < 1e-5
    assert ess.gric_e is not None and ess.gric_h is not None and ess.gric_e < ess.gric_h


def test_scale_from_exact_depth(street: SyntheticSequence) -> None:
    T = street.T_ref_cur(2)
    corr = corr_of(street, 2)
    t_dir = T[:3, 3] / np.linalg.norm(T[:3, 3])
    z_tri, z_depth = depth_pairs_for_scale(corr, T[:3, :3], t_dir, street.camera.K, street.depths[2])
    for method in ScaleMethod:
        res = scale_from_depth_ratio(z_tri, z_depth, ScaleConfig(method=method), np.random.default_rng(0))
        assert res.scale == pytest.approx(np.linalg.norm(T[:3, 3]), rel=1e-6)


def test_scale_consensus_ignores_outliers_and_is_deterministic() -> None:
    rng = np.random.default_rng(1)
    z_tri = rng.uniform(2, 30, 400)
    z_depth = 2.5 * z_tri * (1 + rng.normal(0, 0.02, 400))
    z_depth[:150] *= rng.uniform(1.5, 4.0, 150)  # 37 % gross outliers
    cfg = ScaleConfig()
    a = scale_from_depth_ratio(z_tri, z_depth, cfg, np.random.default_rng(0))
    b = scale_from_depth_ratio(z_tri, z_depth, cfg, np.random.default_rng(99))
    assert a.scale == b.scale and a.scale == pytest.approx(2.5, rel=0.01)
    assert 230 <= a.num_inliers <= 260


def test_scale_needs_enough_points() -> None:
    res = scale_from_depth_ratio(np.ones(5), np.ones(5), ScaleConfig(), np.random.default_rng(0))
    assert res.scale is None and res.failure is not None and "5 points" in res.failure


def test_bilinear_inverse_depth_is_exact_on_a_plane_and_refuses_edges() -> None:
    h, w = 20, 30
    ys, xs = np.mgrid[0:h, 0:w].astype(float)
    inv = 0.1 + 0.004 * xs + 0.002 * ys  # a plane has affine inverse depth
    depth = 1.0 / inv
    kp = np.array([[3.3, 4.7], [10.5, 10.5], [28.9, 2.0]])
    z = sample_depth_bilinear(depth, kp)
    expected = 1.0 / (0.1 + 0.004 * kp[:, 0] + 0.002 * kp[:, 1])
    assert z[:2] == pytest.approx(expected[:2], rel=1e-12)
    depth[10:, 11:] = 50.0  # a depth edge next to (10.5, 10.5)
    assert sample_depth_bilinear(depth, kp)[1] == 0.0


@pytest.mark.parametrize("solver", list(PnPSolver))
@pytest.mark.parametrize("refine", [True, False])
def test_pnp_recovers_exact_metric_pose(street: SyntheticSequence, solver: PnPSolver, refine: bool) -> None:
    T = street.T_ref_cur(3)
    config = PnPConfig(solver=solver, refine=refine)
    res = pose_from_pnp(corr_of(street, 3), street.depths[2], street.camera.K, config, np.random.default_rng(0))
    assert res.T_ref_cur is not None and res.num_inliers > 0.9 * res.num_points
    assert so3_angle_deg(relative_se3(T, res.T_ref_cur)) < 1e-5
    assert np.linalg.norm(res.T_ref_cur[:3, 3] - T[:3, 3]) < 1e-5


def test_guided_pnp_refines_a_good_seed_and_refuses_a_wrong_one(street: SyntheticSequence) -> None:
    T = street.T_ref_cur(3)
    corr, depth, K = corr_of(street, 3), street.depths[2], street.camera.K
    nudged = T.copy()
    nudged[:3, 3] *= 1.002  # E+scale a little off: PnP's own optimum is found from it
    res = pose_from_pnp_guided(nudged, corr, depth, K, PnPConfig(), 500)
    assert res is not None and res.T_ref_cur is not None and res.num_inliers > 0.9 * res.num_points
    assert np.linalg.norm(res.T_ref_cur[:3, 3] - T[:3, 3]) < 1e-4
    wrong = T.copy()
    wrong[:3, 3] *= -1.0  # a folded direction explains little of the depth: no seed, RANSAC must run
    assert pose_from_pnp_guided(wrong, corr, depth, K, PnPConfig(), 500) is None
    assert pose_from_pnp_guided(nudged, corr, depth, K, PnPConfig(guided_min_inlier_ratio=None), 500) is None


@pytest.mark.parametrize("solver", list(PnPSolver))
def test_pnp_on_points_of_no_spread_is_a_value_not_an_exception(solver: PnPSolver) -> None:
    """Triangulated monocular depth can lift every point to (nearly) one spot: SQPnP raises on that inside
    OpenCV, and PnP must answer with a pose or a failure, never the exception."""
    import cv2

    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    depth = np.full((480, 640), 5.0)
    cv2.setRNGSeed(0)  # RANSAC's samples: several of these 40 reach SQPnP's refusal
    for seed in range(40):
        rng = np.random.default_rng(seed)
        kp_ref = 100.0 + 1e-3 * rng.uniform(-1, 1, (60, 2))  # one pixel's depth, 60 times
        kp_cur = kp_ref + rng.normal(0.0, 0.5, kp_ref.shape)
        res = pose_from_pnp(Correspondences(kp_ref, kp_cur, np.zeros(60)), depth, K, PnPConfig(solver=solver),
                            np.random.default_rng(0))  # fmt: skip
        assert (res.T_ref_cur is None) == (res.failure is not None)


def test_pnp_without_depth_fails_as_a_value(street: SyntheticSequence) -> None:
    res = pose_from_pnp(
        corr_of(street, 1), np.zeros((192, 640)), street.camera.K, PnPConfig(), np.random.default_rng(0)
    )
    assert res.T_ref_cur is None and res.failure is not None


def test_essential_with_too_few_points_is_a_value() -> None:
    c = Correspondences(np.zeros((5, 2)), np.ones((5, 2)), np.zeros(5))
    res = pose_from_essential(c, np.eye(3), EssentialConfig(), np.random.default_rng(0))
    assert res.failure is not None and "too few" in res.failure


def test_gric_sigma_is_fixed_only_where_pnp_has_a_sensors_depth() -> None:
    """A frame starting off (8 cm forward, 4–40 m deep, 0.05 px noise): under the fixed 0.8 px σ GRIC takes
    the parallax for noise and prefers a homography; σ estimated from the residuals sees the translation.
    By default σ is fixed only where PnP would run on a sensor's depth, not on a network's."""
    import cv2

    K = np.array([[370.0, 0, 320], [0, 368, 96], [0, 0, 1]])
    rng = np.random.default_rng(0)
    X_ref = rng.uniform([-10, -3, 4], [10, 3, 40], (2000, 3))
    R_cur_ref, t_cur_ref = cv2.Rodrigues(np.array([0.002, 0.01, 0.0]))[0], np.array([0.0, 0.0, -0.08])

    def project(X: np.ndarray) -> np.ndarray:
        p = X @ K.T
        return p[:, :2] / p[:, 2:]

    ref, cur = project(X_ref), project(X_ref @ R_cur_ref.T + t_cur_ref)
    inside = np.all((ref > 0) & (ref < (640, 192)) & (cur > 0) & (cur < (640, 192)), axis=1)
    corr = Correspondences(ref[inside], cur[inside] + rng.normal(0, 0.05, (int(inside.sum()), 2)),
                           np.zeros(int(inside.sum())))

    def failure(config: EssentialConfig, fallback: DepthOrigin | None) -> str | None:
        return pose_from_essential(corr, K, config, np.random.default_rng(0), fallback).failure

    default = EssentialConfig()
    assert default.gric_sigma is GricSigma.AUTO_WITHOUT_SENSOR_DEPTH
    assert failure(default, None) is None and failure(default, DepthOrigin.NETWORK) is None
    assert failure(default, DepthOrigin.SENSOR) == "GRIC prefers a homography"
    assert failure(EssentialConfig(gric_sigma=GricSigma.FIXED), None) == "GRIC prefers a homography"
    before = EssentialConfig(gric_sigma=GricSigma.AUTO_WITHOUT_DEPTH)
    assert failure(before, DepthOrigin.NETWORK) == "GRIC prefers a homography" and failure(before, None) is None


def test_rotation_only_fit() -> None:
    import cv2

    K = np.array([[370.0, 0, 320], [0, 368, 96], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.01, -0.02, 0.005]))[0]
    rng = np.random.default_rng(0)
    X = rng.uniform([-10, -3, 5], [10, 3, 40], (500, 3))
    p_ref = X @ K.T
    p_cur = (X @ R) @ K.T  # X_ref = R X_cur
    c = Correspondences(p_ref[:, :2] / p_ref[:, 2:], p_cur[:, :2] / p_cur[:, 2:], np.zeros(500))
    res = rotation_from_bearings(c, K, 1.0, np.random.default_rng(0))
    assert res.R_ref_cur is not None and so3_angle_deg(R.T @ res.R_ref_cur) < 1e-6
