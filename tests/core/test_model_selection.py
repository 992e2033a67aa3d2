import cv2
import numpy as np
import pytest

from dfvo_core.model_selection import fundamental_from_essential, gric, homography_sampson_sq, sampson_sq

K = np.array([[370.0, 0, 320], [0, 368.0, 96], [0, 0, 1]])


def project(X: np.ndarray) -> np.ndarray:
    p = X @ K.T
    return p[:, :2] / p[:, 2:]


def two_views(translation: np.ndarray, planar: bool, noise: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = rng.uniform([-10, -3, 5], [10, 3, 40], (1000, 3))
    if planar:
        X[:, 2] = 20.0
    R = cv2.Rodrigues(np.array([0.0, 0.03, 0.0]))[0]
    X_cur = (X - translation) @ R  # X_ref = R X_cur + t
    kp_ref = project(X) + rng.normal(0, noise, (1000, 2))
    kp_cur = project(X_cur) + rng.normal(0, noise, (1000, 2))
    return kp_ref, kp_cur


def test_residuals_vanish_for_true_models() -> None:
    t = np.array([0.1, 0.0, 1.0])
    kp_ref, kp_cur = two_views(t, planar=False, noise=0.0)
    R = cv2.Rodrigues(np.array([0.0, 0.03, 0.0]))[0]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ R
    assert sampson_sq(fundamental_from_essential(E, K), kp_cur, kp_ref).max() < 1e-12
    kp_ref, kp_cur = two_views(t, planar=True, noise=0.0)
    H, _ = cv2.findHomography(kp_cur, kp_ref, 0)
    assert homography_sampson_sq(H, kp_cur, kp_ref).max() < 1e-8


def test_homography_residual_matches_transfer_error_scale() -> None:
    kp_ref, kp_cur = two_views(np.array([0.0, 0.0, 1.0]), planar=True, noise=0.0)
    H, _ = cv2.findHomography(kp_cur, kp_ref, 0)
    shifted = kp_ref + np.array([0.5, 0.0])  # 0.5 px error in one image only
    e = np.sqrt(homography_sampson_sq(H, kp_cur, shifted))
    # first-order geometric distance splits the error between the views: ≈ 0.5 / √2
    assert np.median(e) == pytest.approx(0.5 / np.sqrt(2), rel=0.05)


def test_gric_prefers_homography_without_parallax_and_essential_with_it() -> None:
    def scores(t: np.ndarray, planar: bool) -> tuple[float, float]:
        kp_ref, kp_cur = two_views(t, planar, noise=0.1)
        E, _ = cv2.findEssentialMat(kp_cur, kp_ref, K, method=cv2.USAC_MAGSAC, threshold=0.3)
        H, _ = cv2.findHomography(kp_cur, kp_ref, cv2.RANSAC, 1.0)
        ge = gric(sampson_sq(fundamental_from_essential(E[:3], K), kp_cur, kp_ref), 0.2, 3, 5)
        gh = gric(homography_sampson_sq(H, kp_cur, kp_ref), 0.2, 2, 8)
        return ge, gh

    ge, gh = scores(np.array([0.2, 0.0, 1.0]), planar=False)
    assert ge < gh
    ge, gh = scores(np.array([0.0, 0.0, 0.0]), planar=False)  # pure rotation
    assert gh < ge
    ge, gh = scores(np.array([0.2, 0.0, 1.0]), planar=True)
    assert gh < ge


def test_gric_formula() -> None:
    e = np.array([0.0, 1.0, 100.0])
    # ρ = min(e/σ², λ3(r−d)); σ = 1, d = 3 → cap 2
    expected = (0 + 1 + 2) + np.log(4) * 3 * 3 + np.log(12) * 5
    assert gric(e, 1.0, d=3, k=5) == pytest.approx(expected)
