"""``dfvo bench bundle``: the windowed bundle adjustment's solver, timed and scored on synthetic windows.

Each window: ``keyframes`` cameras moving forward and turning, ``points`` points seen in 80 % of them
with 0.5 px of pixel noise and 3 % of depth noise, 2 % of the observations wrong by 25 px in x and y, the
poses after the first perturbed by 1 cm–5 cm and 0.5°. Timed: :func:`dfvo_core.bundle.adjust_bundle`
(SciPy's sparse trust-region solver, what the map uses) and, where it is installed (``pip install
gtsam``; BSD), GTSAM's Levenberg–Marquardt on the same factors (projection, range prior from the
depth, Huber on both, the first pose fixed): the measurement that chose the solver. Budgets:
``iterations`` evaluations for SciPy (in 3 reweighted rounds, as the map runs it), ``iterations``
Levenberg–Marquardt iterations for GTSAM. ``scipy_motion_prior``: SciPy again with the map's optional
prior from the tracker's motion between keyframes (here the truth's, its rotation 0.1° off; rotation only,
as ``[map] odometry_sigma_rel`` = 10 makes it), which costs what its analytic Jacobian costs.
"""

from __future__ import annotations

import importlib
import statistics
import time
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from dfvo_core.bundle import adjust_bundle
from dfvo_core.se3 import se3_inverse

__all__ = ["bench_bundle", "synthetic_window"]

F = 370.0
K = np.array([[F, 0, 319.5], [0, F, 95.5], [0, 0, 1.0]])  # the KITTI working camera (640×192)
PIXEL_SIGMA, DEPTH_SIGMA, HUBER = 0.5, 0.03, 2.0


def synthetic_window(keyframes: int, points: int, seed: int) -> dict[str, Any]:
    """A KITTI-like window with its truth ``T_w``: 20 % of the observations missing, 2 % off by 25 px,
    depth priors with 3 % noise, starting poses and points perturbed."""
    rng = np.random.default_rng(seed)
    T_w = np.tile(np.eye(4), (keyframes, 1, 1))
    for k in range(keyframes):
        T_w[k, :3, :3] = Rotation.from_rotvec([0.0, 0.02 * k, 0.0]).as_matrix()
        T_w[k, :3, 3] = [0.05 * k, 0.0, 1.0 * k]
    X = np.column_stack([rng.uniform(-8, 8, points), rng.uniform(-2, 1.5, points), rng.uniform(8, 30, points)])
    T_c_w = se3_inverse(T_w)
    Pc = np.einsum("kij,pj->kpi", T_c_w[:, :3, :3], X) + T_c_w[:, None, :3, 3]
    obs = Pc[..., :2] / Pc[..., 2:] * F + K[:2, 2] + rng.normal(0, PIXEL_SIGMA, (keyframes, points, 2))
    obs[rng.random((keyframes, points)) > 0.8] = np.nan
    wrong = rng.random((keyframes, points)) < 0.02
    obs[wrong] += 25.0
    depth = Pc[..., 2] * (1 + rng.normal(0, DEPTH_SIGMA, (keyframes, points)))
    start = T_c_w.copy()
    for k in range(1, keyframes):
        start[k, :3, :3] = Rotation.from_rotvec(rng.normal(0, np.deg2rad(0.5), 3)).as_matrix() @ start[k, :3, :3]
        start[k, :3, 3] += rng.normal(0, 0.03, 3)
    X0 = X + rng.normal(0, 0.2, X.shape)
    return {"T_w": T_w, "start": start, "X0": X0, "obs": obs.astype(np.float32), "depth": depth.astype(np.float32)}


def _error_m(T_c_w: np.ndarray, T_w: np.ndarray) -> float:
    return float(np.median([np.linalg.norm(se3_inverse(T_c_w[k])[:3, 3] - T_w[k, :3, 3]) for k in range(1, len(T_w))]))


def _motion_prior(w: dict[str, Any], seed: int) -> np.ndarray:
    """(K,4,4) camera k−1 from camera k as the truth has it, each rotation 0.1° off."""
    rng = np.random.default_rng(seed + 1000)
    T_w = w["T_w"]
    prior = np.tile(np.eye(4), (len(T_w), 1, 1))
    for k in range(1, len(T_w)):
        prior[k] = se3_inverse(T_w[k - 1]) @ T_w[k]
        prior[k, :3, :3] = Rotation.from_rotvec(rng.normal(0, np.deg2rad(0.1), 3)).as_matrix() @ prior[k, :3, :3]
    return prior


def _scipy(w: dict[str, Any], evaluations: int, prior: np.ndarray | None = None) -> tuple[float, float]:
    start = time.perf_counter()
    r = adjust_bundle(K, w["start"], w["X0"], w["obs"], w["depth"], pixel_sigma_px=PIXEL_SIGMA,
                      depth_sigma_rel=DEPTH_SIGMA, huber=HUBER, max_evaluations=evaluations, T_prev_cur_k44=prior,
                      odometry_sigma_rel=10.0, odometry_sigma_deg=0.1)  # fmt: skip
    return (time.perf_counter() - start) * 1e3, _error_m(r.T_c_w_k44, w["T_w"])


def _gtsam(w: dict[str, Any], iterations: int) -> tuple[float, float] | None:
    try:  # optional (not a dependency): only this measurement uses it
        gtsam: Any = importlib.import_module("gtsam")
    except ImportError:
        return None
    L, X = gtsam.symbol_shorthand.L, gtsam.symbol_shorthand.X

    start = time.perf_counter()
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    cal = gtsam.Cal3_S2(F, F, 0.0, K[0, 2], K[1, 2])
    huber = gtsam.noiseModel.mEstimator.Huber.Create(HUBER)
    pixel = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Isotropic.Sigma(2, PIXEL_SIGMA))
    T_w0 = se3_inverse(w["start"])
    for k in range(len(T_w0)):
        values.insert(X(k), gtsam.Pose3(T_w0[k]))
    graph.add(gtsam.NonlinearEqualityPose3(X(0), gtsam.Pose3(T_w0[0])))
    for p, point in enumerate(w["X0"]):
        values.insert(L(p), gtsam.Point3(*point))
    obs, depth = w["obs"].astype(np.float64), w["depth"].astype(np.float64)
    rays = np.linalg.norm(np.linalg.solve(K, np.concatenate([obs, np.ones((*obs.shape[:2], 1))], axis=2)
                                          .reshape(-1, 3).T).T, axis=1).reshape(obs.shape[:2])  # fmt: skip
    for k, p in zip(*np.nonzero(np.isfinite(obs[..., 0])), strict=True):
        graph.add(gtsam.GenericProjectionFactorCal3_S2(gtsam.Point2(*obs[k, p]), pixel, X(k), L(p), cal))
        distance = depth[k, p] * rays[k, p]
        noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Isotropic.Sigma(1, DEPTH_SIGMA * distance))
        graph.add(gtsam.RangeFactor3D(X(k), L(p), distance, noise))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(iterations)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    ms = (time.perf_counter() - start) * 1e3
    T_c_w = se3_inverse(np.stack([result.atPose3(X(k)).matrix() for k in range(len(T_w0))]))
    return ms, _error_m(T_c_w, w["T_w"])


def bench_bundle(windows: int = 8, keyframes: int = 6, points: int = 250, evaluations: int = 6) -> dict[str, Any]:
    """Median ms and median pose error over ``windows`` synthetic windows, per solver (interleaved)."""
    data = [synthetic_window(keyframes, points, seed) for seed in range(windows)]
    _scipy(data[0], evaluations)  # warm-up
    scipy_runs, prior_runs = [], []
    gtsam_runs: list[tuple[float, float]] = []
    for seed, w in enumerate(data):
        scipy_runs.append(_scipy(w, evaluations))
        prior_runs.append(_scipy(w, evaluations, _motion_prior(w, seed)))
        g = _gtsam(w, evaluations)
        if g is not None:
            gtsam_runs.append(g)
    before = statistics.median(_error_m(w["start"], w["T_w"]) for w in data)

    def summary(runs: list[tuple[float, float]]) -> dict[str, float] | None:
        if not runs:
            return None
        return {"median_ms": statistics.median(r[0] for r in runs),
                "median_error_m": statistics.median(r[1] for r in runs)}  # fmt: skip

    out: dict[str, Any] = {"windows": windows, "keyframes": keyframes, "points": points, "iterations": evaluations,
           "error_before_m": before, "scipy": summary(scipy_runs), "scipy_motion_prior": summary(prior_runs),
           "gtsam": summary(gtsam_runs)}  # fmt: skip
    out["motion_prior_over_scipy_time"] = out["scipy_motion_prior"]["median_ms"] / out["scipy"]["median_ms"]
    if out["gtsam"] is not None and out["scipy"] is not None:
        out["gtsam_over_scipy_time"] = out["gtsam"]["median_ms"] / out["scipy"]["median_ms"]
    return out
