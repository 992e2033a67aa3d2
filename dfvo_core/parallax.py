"""How well a frame's correspondences fix the translation direction of an essential matrix.

For ``T_ref_cur = [R | t]`` (unit t) each correspondence constrains t through the epipolar residual
``eᵢ = f_refᵢ · (t × R f_curᵢ) = t · aᵢ`` with ``aᵢ = R f_curᵢ × f_refᵢ`` (normalised coordinates,
z = 1). Pixel noise σ moves ``eᵢ`` by ``(σ/f)·‖(t × R f_cur, f_ref × t)‖``, so the Fisher
information on t is ``M = Σ aᵢaᵢᵀ / varᵢ``; restricted to the plane orthogonal to t (t is a unit
vector), its smaller eigenvalue λ gives the direction's standard error ``1/√λ`` radians. With little
parallax (tiny baseline, or a baseline small against the rotation) the ``aᵢ`` are short and the error
is large: the essential matrix then has no translation direction to give, whatever GRIC says.
``parallax_px`` is the median of the rotation-compensated flow, the same evidence in pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dfvo_core.se3 import skew
from dfvo_core.triangulation import bearings_from_pixels
from dfvo_core.types import Correspondences

__all__ = ["DirectionEvidence", "direction_evidence", "rotation_compensated_flow_px"]

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class DirectionEvidence:
    t_sigma_deg: float  # standard error of the unit translation's direction
    parallax_px: float  # median rotation-compensated flow of the points


def direction_evidence(corr: Correspondences, R_ref_cur: F64, t_ref_cur: F64, K: F64, sigma_px: float,
                       weight: float = 1.0) -> DirectionEvidence:  # fmt: skip
    """``weight``: how many points each of ``corr`` stands for (a spread sample of more)."""
    f_ref = bearings_from_pixels(corr.kp_ref_n2, K)
    f_cur_in_ref = bearings_from_pixels(corr.kp_cur_n2, K) @ R_ref_cur.T
    t = t_ref_cur / np.linalg.norm(t_ref_cur)
    u, v = f_cur_in_ref, f_ref  # a = u × v, written out (np.cross costs ~6x more on these sizes)
    a = np.column_stack([u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1], u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2],
                         u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]])  # fmt: skip
    t_x = skew(t).T  # rows @ t_x = t × rows; |f_ref × t| = |t × f_ref|
    var = (np.sum((f_cur_in_ref @ t_x) ** 2, axis=1) + np.sum((f_ref @ t_x) ** 2, axis=1)) * (
        sigma_px / np.sqrt(K[0, 0] * K[1, 1])
    ) ** 2
    M = weight * (a / np.maximum(var, 1e-300)[:, None]).T @ a
    P = np.eye(3) - np.outer(t, t)
    lam = np.linalg.eigvalsh(P @ M @ P)  # ascending; lam[0] ≈ 0 along t
    sigma = float(np.degrees(1.0 / np.sqrt(lam[1]))) if lam[1] > 0 else 180.0
    parallax = float(np.median(rotation_compensated_flow_px(corr, R_ref_cur, K)))
    return DirectionEvidence(min(sigma, 180.0), parallax)


def rotation_compensated_flow_px(corr: Correspondences, R_ref_cur: F64, K: F64) -> F64:
    """(N,) distance between each ref point and where R alone moves its cur point: the parallax."""
    f = bearings_from_pixels(corr.kp_cur_n2, K) @ R_ref_cur.T
    x = K[0, 0] * f[:, 0] / f[:, 2] + K[0, 2]
    y = K[1, 1] * f[:, 1] / f[:, 2] + K[1, 2]
    out: F64 = np.hypot(x - corr.kp_ref_n2[:, 0], y - corr.kp_ref_n2[:, 1])
    return out
