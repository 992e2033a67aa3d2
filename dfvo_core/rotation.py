"""Pure-rotation fit from bearing correspondences: the fallback when E is rejected and no depth exists.

With (near) zero translation, ``f_ref ∝ R_ref_cur · f_cur``; the rotation that best aligns unit
bearings is the orthogonal Procrustes (Kabsch) solution, wrapped in a deterministic RANSAC over
minimal 2-point samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dfvo_core.triangulation import bearings_from_pixels
from dfvo_core.types import Correspondences

__all__ = ["RotationResult", "rotation_from_bearings"]

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class RotationResult:
    R_ref_cur: F64 | None
    num_inliers: int
    failure: str | None = None


def _kabsch(a_n3: F64, b_n3: F64) -> F64:
    """Rotation R minimising Σ‖aᵢ − R bᵢ‖²."""
    H = b_n3.T @ a_n3
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R: F64 = Vt.T @ D @ U.T
    return R


def rotation_from_bearings(
    corr: Correspondences, K: F64, threshold_px: float, rng: np.random.Generator, trials: int = 64
) -> RotationResult:
    n = len(corr)
    if n < 3:
        return RotationResult(None, 0, f"too few correspondences for a rotation ({n})")
    f_ref = bearings_from_pixels(corr.kp_ref_n2, K)
    f_cur = bearings_from_pixels(corr.kp_cur_n2, K)
    a = f_ref / np.linalg.norm(f_ref, axis=1, keepdims=True)
    b = f_cur / np.linalg.norm(f_cur, axis=1, keepdims=True)
    tol = threshold_px / float(K[0, 0])  # angular tolerance (rad) ≈ pixels / focal length
    best = np.zeros(n, dtype=bool)
    for _ in range(trials):
        idx = rng.choice(n, size=2, replace=False)
        R = _kabsch(a[idx], b[idx])
        inl = np.linalg.norm(a - b @ R.T, axis=1) < tol
        if inl.sum() > best.sum():
            best = inl
    if best.sum() < 3:
        return RotationResult(None, int(best.sum()), "no rotation consensus")
    R = _kabsch(a[best], b[best])
    best = np.linalg.norm(a - b @ R.T, axis=1) < tol
    if best.sum() >= 3:
        R = _kabsch(a[best], b[best])
    return RotationResult(R, int(best.sum()))
