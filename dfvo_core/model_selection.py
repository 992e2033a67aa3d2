"""Torr's GRIC, choosing between an essential matrix and a homography (Torr, 1998; Zhan et al., ICRA 2020, §III).

``GRIC = Σᵢ min(eᵢ²/σ², λ₃(r − d)) + λ₁·d·n + λ₂·k`` with r = 4, λ₁ = ln r, λ₂ = ln(r·n), λ₃ = 2.
E has d = 3, k = 5; H has d = 2, k = 8. The lower score wins. Residuals are first-order geometric
(Sampson) distances in pixels, vectorised (the reference builds an N×N product and loops in Python).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "fundamental_from_essential",
    "gric",
    "homography_sampson_sq",
    "sampson_sq",
]

F64 = NDArray[np.float64]


def fundamental_from_essential(E: F64, K: F64) -> F64:
    """``F = K⁻ᵀ E K⁻¹`` with the full K (fx and fy)."""
    K_inv = np.linalg.inv(K)
    F: F64 = K_inv.T @ E @ K_inv
    return F


def sampson_sq(F: F64, kp_cur_n2: F64, kp_ref_n2: F64) -> F64:
    """(N,) squared Sampson distance of ``m_refᵀ F m_cur = 0`` (F maps cur pixels to ref epipolar lines)."""
    m0 = np.column_stack([kp_cur_n2, np.ones(len(kp_cur_n2))])
    m1 = np.column_stack([kp_ref_n2, np.ones(len(kp_ref_n2))])
    Fm0 = m0 @ F.T  # rows: F m0
    Ftm1 = m1 @ F  # rows: Fᵀ m1
    num = np.einsum("ij,ij->i", m1, Fm0) ** 2
    den = Fm0[:, 0] ** 2 + Fm0[:, 1] ** 2 + Ftm1[:, 0] ** 2 + Ftm1[:, 1] ** 2
    out: F64 = num / np.maximum(den, 1e-300)
    return out


def homography_sampson_sq(H: F64, kp_cur_n2: F64, kp_ref_n2: F64) -> F64:
    """(N,) squared first-order geometric distance of ``m_ref ~ H m_cur`` (Torr's homography residual).

    The two algebraic residuals of ``m_ref × (H m_cur)`` and their Jacobian J (2x4) with respect to
    (x_cur, y_cur, x_ref, y_ref) give ``eᵀ (J Jᵀ)⁻¹ e``.
    """
    x, y = kp_cur_n2[:, 0], kp_cur_n2[:, 1]
    u, v = kp_ref_n2[:, 0], kp_ref_n2[:, 1]
    h = H.ravel()
    a = h[0] * x + h[1] * y + h[2]  # (H m)_1
    b = h[3] * x + h[4] * y + h[5]  # (H m)_2
    c = h[6] * x + h[7] * y + h[8]  # (H m)_3
    e1 = u * c - a
    e2 = v * c - b
    # derivatives w.r.t. x, y, u, v
    j1 = np.stack([u * h[6] - h[0], u * h[7] - h[1], c, np.zeros_like(c)], axis=1)
    j2 = np.stack([v * h[6] - h[3], v * h[7] - h[4], np.zeros_like(c), c], axis=1)
    s11 = np.einsum("ij,ij->i", j1, j1)
    s12 = np.einsum("ij,ij->i", j1, j2)
    s22 = np.einsum("ij,ij->i", j2, j2)
    det = np.maximum(s11 * s22 - s12**2, 1e-300)
    out: F64 = (s22 * e1**2 - 2.0 * s12 * e1 * e2 + s11 * e2**2) / det
    return out


def gric(residual_sq_px2: F64, sigma_px: float, d: int, k: int, r: int = 4, lambda3: float = 2.0) -> float:
    """Geometric robust information criterion of a model with ``d`` dimensions and ``k`` parameters."""
    n = residual_sq_px2.size
    rho = np.minimum(residual_sq_px2 / sigma_px**2, lambda3 * (r - d))
    return float(rho.sum() + np.log(r) * d * n + np.log(r * n) * k)
