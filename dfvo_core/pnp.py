"""PnP on the reference frame's depth, the fallback when E is unstable (Zhan et al., ICRA 2020, §III).

Ref pixels with valid depth are back-projected, ``X_ref = z·K⁻¹[x, y, 1]ᵀ``, and matched to their cur
pixels; ``solvePnPRansac`` gives ``T_cur_ref``, which is inverted to ``T_ref_cur``. Unlike the
reference, the result is refined on its inliers and rejected (a value, not identity) when too few
points support it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from dfvo_core.config import PnPConfig
from dfvo_core.scale import sample_depth_nearest
from dfvo_core.se3 import se3_from_rt, se3_inverse
from dfvo_core.triangulation import bearings_from_pixels
from dfvo_core.types import Correspondences, spread_indices

__all__ = ["PnPResult", "pose_from_pnp", "refine_pnp"]

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class PnPResult:
    T_ref_cur: F64 | None  # (4,4) metric motion, or None with ``failure`` set
    num_inliers: int
    num_points: int
    failure: str | None = None


def _points(corr: Correspondences, depth_ref_hw: NDArray[np.floating], K: F64) -> tuple[F64, F64]:
    """(ref points lifted by their depth (M,3), their cur pixels (M,2)) where the depth is valid."""
    h, w = depth_ref_hw.shape
    kp_cur = corr.kp_cur_n2
    inside = (kp_cur[:, 0] >= 0) & (kp_cur[:, 0] <= w - 1) & (kp_cur[:, 1] >= 0) & (kp_cur[:, 1] <= h - 1)
    z = sample_depth_nearest(depth_ref_hw, corr.kp_ref_n2)
    ok = inside & (z > 0) & np.isfinite(z)
    return bearings_from_pixels(corr.kp_ref_n2[ok], K) * z[ok, None], kp_cur[ok]


def pose_from_pnp(
    corr: Correspondences,
    depth_ref_hw: NDArray[np.floating],
    K: F64,
    config: PnPConfig,
    rng: np.random.Generator,
    refine: bool | None = None,
) -> PnPResult:
    """``refine`` overrides ``config.refine`` (a caller that may discard the pose refines it later with
    :func:`refine_pnp`)."""
    X_ref, pts = _points(corr, depth_ref_hw, K)
    n = len(pts)
    if n < max(config.min_points, 4):
        return PnPResult(None, 0, n, f"only {n} points with reference depth for PnP")
    # RANSAC on an evenly spread subset; its pose's inliers are then counted (and refined) on all points
    subset = spread_indices(n, config.ransac_points or n)
    best: tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.intp]] | None = None
    for run in range(config.repeat):
        order = subset[rng.permutation(subset.size)] if config.repeat > 1 or run > 0 else subset
        found, rvec, tvec, inl = cv2.solvePnPRansac(
            X_ref[order],
            pts[order],
            K,
            None,
            iterationsCount=config.iterations,
            reprojectionError=config.reprojection_px,
            confidence=config.confidence,
        )
        if not found or inl is None:
            continue
        inl_orig = order[np.asarray(inl).ravel()]
        if subset.size < n:
            projected = cv2.projectPoints(X_ref, rvec, tvec, K, None)[0].reshape(-1, 2)
            inl_orig = np.flatnonzero(np.linalg.norm(projected - pts, axis=1) < config.reprojection_px)
        if best is None or inl_orig.size > best[2].size:
            best = (np.asarray(rvec, dtype=np.float64), np.asarray(tvec, dtype=np.float64), inl_orig)
    if best is None:
        return PnPResult(None, 0, n, "PnP RANSAC found no pose")
    rvec, tvec, inl = best
    if inl.size < max(config.min_points, config.min_inlier_ratio * n):
        return PnPResult(None, int(inl.size), n, f"PnP supported by only {inl.size} of {n} points")
    if config.refine if refine is None else refine:
        rvec, tvec = (
            np.asarray(v, dtype=np.float64) for v in cv2.solvePnPRefineLM(X_ref[inl], pts[inl], K, None, rvec, tvec)
        )
    R_cur_ref = np.asarray(cv2.Rodrigues(rvec)[0], dtype=np.float64)
    T_cur_ref = se3_from_rt(R_cur_ref, tvec.ravel())
    return PnPResult(se3_inverse(T_cur_ref), int(inl.size), n)


def refine_pnp(
    T_ref_cur: F64, corr: Correspondences, depth_ref_hw: NDArray[np.floating], K: F64, config: PnPConfig
) -> F64:
    """Levenberg–Marquardt refinement of a PnP pose on the points it reprojects within the threshold."""
    X_ref, pts = _points(corr, depth_ref_hw, K)
    T_cur_ref = se3_inverse(T_ref_cur)
    rvec = cv2.Rodrigues(T_cur_ref[:3, :3])[0]
    tvec = T_cur_ref[:3, 3].reshape(3, 1).copy()
    projected = cv2.projectPoints(X_ref, rvec, tvec, K, None)[0].reshape(-1, 2)
    inl = np.linalg.norm(projected - pts, axis=1) < config.reprojection_px
    if inl.sum() < max(config.min_points, 4):
        return T_ref_cur
    r, t = cv2.solvePnPRefineLM(X_ref[inl], pts[inl], K, None, rvec, tvec)
    return se3_inverse(se3_from_rt(np.asarray(cv2.Rodrigues(r)[0], dtype=np.float64), np.ravel(t)))
