"""Windowed bundle adjustment with SciPy's sparse ``least_squares`` (trust-region reflective, LSMR).

Unknowns: the camera-from-world poses of the window's keyframes after the first ``fixed`` (the gauge),
and the world positions of the points a free keyframe sees. Residuals, whitened by their σ: each
observation's reprojection (x and y, pixels / ``pixel_sigma_px``) and, where the keyframe had depth
there, the point's depth against it (relative error / ``depth_sigma_rel``: the depth's weight by its
source). A robust loss at ``huber`` σ bounds what a wrong track costs: Huber (linear beyond it) or
Cauchy (``loss="cauchy"``, redescending: a track many σ off stops pulling at all). The Jacobian is analytic
and sparse, the optional prior from the tracker's motion between keyframes included. A pose is updated as
``R = R(ω)·R₀, t = R(ω)·t₀ + v``; its ω-columns drop the left Jacobian of SO(3), an invertible factor, so
the stationary points are the exact problem's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix, vstack
from scipy.spatial.transform import Rotation

from dfvo_core.triangulation import bearings_from_pixels

__all__ = ["BundleResult", "adjust_bundle", "odometry_residuals", "odometry_residuals_jacobian"]

F64 = NDArray[np.float64]
RobustLoss = Literal["huber", "cauchy"]


@dataclass(frozen=True)
class BundleResult:
    T_c_w_k44: F64  # (K,4,4) refined camera-from-world poses (the fixed ones unchanged)
    X_w_p3: F64  # (P,3) refined world points (those no free keyframe sees unchanged)
    inlier_kp: NDArray[np.bool_]  # (K,P) observations whose reprojection is within 3 σ after
    cost_before: float
    cost_after: float
    evaluations: int


def _skew_n33(v_n3: F64) -> F64:
    z = np.zeros(len(v_n3))
    x, y, w = v_n3.T
    return np.stack([z, -w, y, w, z, -x, -y, x, z], axis=1).reshape(-1, 3, 3)


def adjust_bundle(
    K: F64,
    T_c_w_k44: F64,
    X_w_p3: F64,
    obs_kp2: NDArray[np.floating],
    depth_kp: NDArray[np.floating],
    *,
    fixed: int = 1,
    pixel_sigma_px: float = 1.0,
    depth_sigma_rel: float = 0.1,
    depth_flat_m: float | None = None,
    T_prev_cur_k44: F64 | None = None,
    odometry_sigma_rel: float = 0.05,
    odometry_sigma_deg: float = 0.5,
    huber: float = 2.0,
    loss: RobustLoss = "huber",
    max_evaluations: int = 12,
    rounds: int = 3,
) -> BundleResult:
    """Refine ``T_c_w_k44`` (keyframes ``fixed``… are free) and the points they see.

    ``obs_kp2[k, p]``: point p's pixel in keyframe k (NaN: unseen); ``depth_kp[k, p]``: its depth
    there (NaN or ≤ 0: none). ``T_prev_cur_k44[k]``: the tracker's motion from keyframe k−1 to k
    (camera k−1 from camera k; entry 0 unused), a prior on the adjusted one with σ
    ``odometry_sigma_rel`` of its length (and 2 mm) and ``odometry_sigma_deg``; None: no prior.
    """
    n_kf, n_pts = obs_kp2.shape[:2]
    seen = np.isfinite(obs_kp2[..., 0])
    depth_ok = np.isfinite(depth_kp) & (depth_kp > 0)
    # a point seen once, with the depth there, fits any pose exactly: it leaves the poses' optimum as it
    # is, so it is not an unknown here; it is placed from its keyframe's adjusted pose afterwards
    single = (seen.sum(axis=0) == 1) & (seen & depth_ok).any(axis=0)
    free_points = np.flatnonzero(seen[fixed:].any(axis=0) & ~single) if n_kf > fixed else np.zeros(0, np.intp)
    inlier = seen.copy()
    if len(free_points) == 0:
        return BundleResult(T_c_w_k44.copy(), X_w_p3.copy(), inlier, 0.0, 0.0, 0)
    column_of = np.full(n_pts, -1)
    column_of[free_points] = np.arange(len(free_points))
    k_i, p_i = np.nonzero(seen[:, free_points])
    p_i = free_points[p_i]
    uv_i2 = obs_kp2[k_i, p_i].astype(np.float64)
    d_all = depth_kp[k_i, p_i].astype(np.float64)
    has_d = np.isfinite(d_all) & (d_all > 0)
    d_j, k_j, p_j = d_all[has_d], k_i[has_d], p_i[has_d]
    # a depth's σ: relative, growing linearly beyond ``depth_flat_m`` (stereo and RGB-D: σ ∝ z²)
    sigma_d = depth_sigma_rel * d_j * np.maximum(1.0, d_j / depth_flat_m) if depth_flat_m else depth_sigma_rel * d_j
    n_pose = 6 * (n_kf - fixed)
    R0, t0 = T_c_w_k44[:, :3, :3], T_c_w_k44[:, :3, 3]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]

    sigma_t = np.zeros(0)
    if T_prev_cur_k44 is not None:
        sigma_t = odometry_sigma_rel * np.linalg.norm(T_prev_cur_k44[1:, :3, 3], axis=1) + 0.002

    def poses(x: F64) -> tuple[F64, F64]:
        xi = x[:n_pose].reshape(-1, 6)
        dR = Rotation.from_rotvec(xi[:, :3]).as_matrix()
        R, t = R0.copy(), t0.copy()
        R[fixed:] = dR @ R0[fixed:]
        t[fixed:] = np.einsum("kij,kj->ki", dR, t0[fixed:]) + xi[:, 3:]
        return R, t

    def unpack(x: F64) -> tuple[F64, F64, F64, F64]:
        xi = x[:n_pose].reshape(-1, 6)
        R, t = poses(x)
        v = np.zeros((n_kf, 3))
        v[fixed:] = xi[:, 3:]
        X = X_w_p3.copy()
        X[free_points] = x[n_pose:].reshape(-1, 3)
        return R, t, v, X

    def camera_points(x: F64) -> tuple[F64, F64, F64, F64, F64]:
        R, t, v, X = unpack(x)
        Pc = np.einsum("nij,nj->ni", R[k_i], X[p_i]) + t[k_i]
        return R, v, X, Pc, Pc[has_d]

    def residuals(x: F64) -> F64:
        _, _, _, Pc, Pd = camera_points(x)
        z = np.maximum(Pc[:, 2], 1e-6)
        ru = (fx * Pc[:, 0] / z + cx - uv_i2[:, 0]) / pixel_sigma_px
        rv = (fy * Pc[:, 1] / z + cy - uv_i2[:, 1]) / pixel_sigma_px
        rd = (Pd[:, 2] - d_j) / sigma_d
        return np.concatenate([np.stack([ru, rv], axis=1).ravel(), rd, odometry(x)])

    def odometry(x: F64) -> F64:
        if T_prev_cur_k44 is None:
            return np.zeros(0)
        return odometry_residuals(*poses(x), T_prev_cur_k44, sigma_t, odometry_sigma_deg)

    def odometry_jacobian(x: F64) -> F64:
        assert T_prev_cur_k44 is not None
        v = np.zeros((n_kf, 3))
        v[fixed:] = x[:n_pose].reshape(-1, 6)[:, 3:]
        return odometry_residuals_jacobian(*poses(x), v, T_prev_cur_k44, sigma_t, odometry_sigma_deg, fixed)

    m, n_d = len(k_i), len(d_j)

    def structure(k_n: NDArray[np.intp], p_n: NDArray[np.intp], per: int, first_row: int) -> tuple[Any, Any, Any]:
        """Rows, columns and which entries exist (a fixed keyframe's pose has no columns), ``per`` rows
        an observation, each with 6 pose and 3 point entries."""
        n = len(k_n)
        pose = 6 * (k_n - fixed)[:, None] + np.arange(6)
        point = (n_pose + 3 * column_of[p_n])[:, None] + np.arange(3)
        cols_n9 = np.concatenate([pose, point], axis=1)
        free_n9 = np.concatenate([np.repeat((k_n >= fixed)[:, None], 6, axis=1), np.ones((n, 3), bool)], axis=1)
        rows = first_row + np.arange(n * per).reshape(n, per)
        return (np.broadcast_to(rows[:, :, None], (n, per, 9)).ravel(),
                np.broadcast_to(cols_n9[:, None, :], (n, per, 9)).ravel(),
                np.broadcast_to(free_n9[:, None, :], (n, per, 9)).ravel())  # fmt: skip

    rows_r, cols_r, keep_r = structure(k_i, p_i, 2, 0)
    rows_d, cols_d, keep_d = structure(k_j, p_j, 1, 2 * m)
    keep = np.concatenate([keep_r, keep_d])
    rows = np.concatenate([rows_r, rows_d])[keep]
    cols = np.concatenate([cols_r, cols_d])[keep]
    shape = (2 * m + n_d, n_pose + 3 * len(free_points))

    def jacobian(x: F64, sqrt_w: F64) -> csr_matrix:
        R, v, _, Pc, _ = camera_points(x)
        z = np.maximum(Pc[:, 2], 1e-6)
        dproj = np.zeros((m, 2, 3))  # d(u, v)/dPc
        dproj[:, 0, 0] = fx / z
        dproj[:, 0, 2] = -fx * Pc[:, 0] / z**2
        dproj[:, 1, 1] = fy / z
        dproj[:, 1, 2] = -fy * Pc[:, 1] / z**2
        dproj /= pixel_sigma_px
        dP_dw = -_skew_n33(Pc - v[k_i])  # ∂Pc/∂ω (less SO(3)'s left Jacobian), ∂Pc/∂v = I, ∂Pc/∂X = R
        J_pc = np.concatenate([dP_dw, np.broadcast_to(np.eye(3), (m, 3, 3)), R[k_i]], axis=2)  # (m,3,9)
        J_r = np.einsum("mij,mjk->mik", dproj, J_pc)  # (m,2,9)
        J_d = J_pc[has_d, 2, :] / sigma_d[:, None]  # (n_d,9)
        data = np.concatenate([J_r.ravel(), J_d.ravel()])
        J = csr_matrix((data[keep] * sqrt_w[rows], (rows, cols)), shape=shape)
        if T_prev_cur_k44 is None:
            return J
        J_o = odometry_jacobian(x) * sqrt_w[shape[0] :, None]
        J_o = np.concatenate([J_o, np.zeros((len(J_o), shape[1] - n_pose))], axis=1)
        return vstack([J, csr_matrix(J_o)], format="csr")

    # the robust loss as iteratively reweighted least squares: weights from the residuals at the start of each
    # round, a linear-loss solve within it (SciPy's own robust losses converge slowly from afar)
    x = np.concatenate([np.zeros(n_pose), X_w_p3[free_points].ravel()])
    cost_before = cost_after = _robust_cost(residuals(x), m, huber, loss)
    evaluations = 0
    rounds = max(1, min(rounds, max_evaluations // 2))  # a round needs 2 evaluations to take a step
    for _ in range(rounds):
        sqrt_w = _robust_sqrt_weights(residuals(x), m, huber, loss)
        solution = least_squares(
            lambda x_, w=sqrt_w: w * residuals(x_), x,
            jac=lambda x_, w=sqrt_w: jacobian(x_, w),
            method="trf", tr_solver="lsmr", x_scale="jac", max_nfev=max(2, max_evaluations // rounds),
            ftol=1e-4, xtol=1e-7, gtol=1e-8, tr_options={"atol": 1e-3, "btol": 1e-3},
        )  # fmt: skip
        evaluations += int(solution.nfev)
        cost = _robust_cost(residuals(solution.x), m, huber, loss)
        if cost >= cost_after:
            break
        x, cost_after = solution.x, cost
    R, t, _, X = unpack(x)
    T = np.tile(np.eye(4), (n_kf, 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, t
    r = residuals(x)[: 2 * m].reshape(m, 2)
    inlier[k_i, p_i] = np.linalg.norm(r, axis=1) < 3.0
    k_s, p_s = np.nonzero(seen & single[None, :])  # the points seen once, where their keyframe now puts them
    k_s, p_s = k_s[k_s >= fixed], p_s[k_s >= fixed]
    P_c = bearings_from_pixels(obs_kp2[k_s, p_s].astype(np.float64), K) * depth_kp[k_s, p_s].astype(np.float64)[:, None]
    X[p_s] = np.einsum("nji,nj->ni", R[k_s], P_c - t[k_s])  # R^T (P_c − t)
    return BundleResult(T, X, inlier, cost_before, cost_after, evaluations)


def odometry_residuals(R_c_w_k33: F64, t_c_w_k3: F64, T_prev_cur_k44: F64, sigma_t_m: F64, sigma_deg: float) -> F64:
    """The window's motion between consecutive keyframes against the tracker's (``T_prev_cur_k44[k]``:
    camera k−1 from camera k, entry 0 unused), whitened: per pair, the translation's 3 residuals (σ
    ``sigma_t_m[k−1]``), then the rotation's (the rotation vector of prior⁻¹ · adjusted, σ ``sigma_deg``)."""
    R_ab = R_c_w_k33[:-1] @ np.swapaxes(R_c_w_k33[1:], 1, 2)  # camera k−1 from camera k
    t_ab = t_c_w_k3[:-1] - np.einsum("kij,kj->ki", R_ab, t_c_w_k3[1:])
    r_t = (t_ab - T_prev_cur_k44[1:, :3, 3]) / sigma_t_m[:, None]
    dR = np.swapaxes(T_prev_cur_k44[1:, :3, :3], 1, 2) @ R_ab
    r_R = Rotation.from_matrix(dR).as_rotvec() / np.deg2rad(sigma_deg)
    return np.concatenate([r_t, r_R], axis=1).ravel()


def odometry_residuals_jacobian(R_c_w_k33: F64, t_c_w_k3: F64, v_k3: F64, T_prev_cur_k44: F64, sigma_t_m: F64,
                                sigma_deg: float, fixed: int) -> F64:  # fmt: skip
    """(6(K−1), 6(K−fixed)) ∂ :func:`odometry_residuals` / ∂ the free poses, analytic, in the left
    perturbations the reprojections' columns use: a pose's ω turns ``R`` and ``t − v`` (``v_k3``: its
    translation update so far), its v moves ``t``. (The ω-columns so differ from the exact ones by SO(3)'s
    left Jacobian, as the reprojections' do: the stationary points are the same.)"""
    R, t, v = R_c_w_k33, t_c_w_k3, v_k3
    n_kf = len(R)
    R_ab = R[:-1] @ np.swapaxes(R[1:], 1, 2)
    R_p_T = np.swapaxes(T_prev_cur_k44[1:, :3, :3], 1, 2)
    J_inv = _so3_left_jacobian_inverse(Rotation.from_matrix(R_p_T @ R_ab).as_rotvec())
    s_t, s_R = sigma_t_m[:, None, None], np.deg2rad(sigma_deg)
    eye, zero = np.broadcast_to(np.eye(3), R_ab.shape), np.zeros_like(R_ab)
    # (pair, 6, 6) blocks: rows (r_t, r_R), columns (ω, v) of keyframe k−1 (a) and of keyframe k (b)
    d_t_ab_d_w_a = _skew_n33(np.einsum("kij,kj->ki", R_ab, t[1:])) - _skew_n33(t[:-1] - v[:-1])
    block_a = np.block([[d_t_ab_d_w_a / s_t, eye / s_t], [J_inv @ R_p_T / s_R, zero]])
    block_b = np.block([[-R_ab @ _skew_n33(v[1:]) / s_t, -R_ab / s_t], [-J_inv @ R_p_T @ R_ab / s_R, zero]])
    J = np.zeros((6 * (n_kf - 1), 6 * (n_kf - fixed)))
    for pair in range(n_kf - 1):
        for block, pose in ((block_a, pair), (block_b, pair + 1)):
            if pose >= fixed:
                J[6 * pair : 6 * pair + 6, 6 * (pose - fixed) : 6 * (pose - fixed) + 6] = block[pair]
    return J


def _so3_left_jacobian_inverse(theta_n3: F64) -> F64:
    """(N,3,3) the inverse of SO(3)'s left Jacobian at each rotation vector (its series near 0)."""
    a = np.linalg.norm(theta_n3, axis=1)[:, None, None]
    W = _skew_n33(theta_n3)
    small = a < 1e-5
    safe = np.where(small, 1.0, a)
    c = np.where(small, 1.0 / 12.0, 1.0 / safe**2 - (1.0 + np.cos(safe)) / (2.0 * safe * np.sin(safe)))
    return np.eye(3) - 0.5 * W + c * (W @ W)


def _per_residual_norm(res: F64, m: int) -> F64:
    """Each residual's observation's norm: an observation's x and y share it."""
    out = np.abs(res)
    out[: 2 * m] = np.repeat(np.linalg.norm(res[: 2 * m].reshape(m, 2), axis=1), 2)
    return out


def _robust_sqrt_weights(res: F64, m: int, c: float, loss: RobustLoss) -> F64:
    """√ of each residual's IRLS weight: Huber min(1, c/a), Cauchy 1/(1 + (a/c)²)."""
    a = _per_residual_norm(res, m)
    if loss == "cauchy":
        return 1.0 / np.sqrt(1.0 + (a / c) ** 2)
    return np.sqrt(np.minimum(1.0, c / np.maximum(a, 1e-12)))


def _robust_cost(res: F64, m: int, c: float, loss: RobustLoss) -> float:
    """Σ ρ(‖r‖) over observations (reprojections as 2-vectors), whitened units: Huber, or Cauchy
    ``c²/2·log(1 + (a/c)²)``."""
    a = _per_residual_norm(res, m)
    a = np.concatenate([a[: 2 * m : 2], a[2 * m :]])
    if loss == "cauchy":
        return float(np.sum(0.5 * c * c * np.log1p((a / c) ** 2)))
    return float(np.sum(np.where(a <= c, 0.5 * a * a, c * (a - 0.5 * c))))
