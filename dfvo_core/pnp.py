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
from dfvo_core.types import Correspondences

__all__ = ["PnPResult", "pose_from_pnp"]

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class PnPResult:
    T_ref_cur: F64 | None  # (4,4) metric motion, or None with ``failure`` set
    num_inliers: int
    num_points: int
    failure: str | None = None


def pose_from_pnp(
    corr: Correspondences,
    depth_ref_hw: NDArray[np.floating],
    K: F64,
    config: PnPConfig,
    rng: np.random.Generator,
) -> PnPResult:
    h, w = depth_ref_hw.shape
    kp_cur = corr.kp_cur_n2
    inside = (kp_cur[:, 0] >= 0) & (kp_cur[:, 0] <= w - 1) & (kp_cur[:, 1] >= 0) & (kp_cur[:, 1] <= h - 1)
    z = sample_depth_nearest(depth_ref_hw, corr.kp_ref_n2)
    ok = inside & (z > 0) & np.isfinite(z)
    n = int(ok.sum())
    if n < max(config.min_points, 4):
        return PnPResult(None, 0, n, f"only {n} points with reference depth for PnP")
    X_ref = bearings_from_pixels(corr.kp_ref_n2[ok], K) * z[ok, None]
    pts = kp_cur[ok]
    best: tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.intp]] | None = None
    for run in range(config.repeat):
        order = rng.permutation(n) if config.repeat > 1 or run > 0 else np.arange(n)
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
        if best is None or inl_orig.size > best[2].size:
            best = (np.asarray(rvec, dtype=np.float64), np.asarray(tvec, dtype=np.float64), inl_orig)
    if best is None:
        return PnPResult(None, 0, n, "PnP RANSAC found no pose")
    rvec, tvec, inl = best
    if inl.size < max(config.min_points, config.min_inlier_ratio * n):
        return PnPResult(None, int(inl.size), n, f"PnP supported by only {inl.size} of {n} points")
    if config.refine:
        rvec, tvec = (
            np.asarray(v, dtype=np.float64) for v in cv2.solvePnPRefineLM(X_ref[inl], pts[inl], K, None, rvec, tvec)
        )
    R_cur_ref = np.asarray(cv2.Rodrigues(rvec)[0], dtype=np.float64)
    T_cur_ref = se3_from_rt(R_cur_ref, tvec.ravel())
    return PnPResult(se3_inverse(T_cur_ref), int(inl.size), n)
