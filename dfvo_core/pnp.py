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

from dfvo_core.config import PnPConfig, PnPSolver
from dfvo_core.scale import sample_depth_nearest
from dfvo_core.se3 import se3_from_rt, se3_inverse
from dfvo_core.triangulation import bearings_from_pixels
from dfvo_core.types import Correspondences, spread_indices

__all__ = ["PnPResult", "pose_from_pnp", "pose_from_pnp_guided", "refine_pnp"]

F64 = NDArray[np.float64]
_SOLVERS = {PnPSolver.ITERATIVE: cv2.SOLVEPNP_ITERATIVE, PnPSolver.SQPNP: cv2.SOLVEPNP_SQPNP}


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


def _reprojection_px(X_ref: F64, T_cur_ref: F64, pts: F64, K: F64) -> F64:
    """(M,) distance between each ref point moved into cur and projected, and its cur pixel (behind the
    camera: +inf)."""
    Xc = X_ref @ T_cur_ref[:3, :3].T + T_cur_ref[:3, 3]
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        err: F64 = np.hypot(K[0, 0] * Xc[:, 0] / z + K[0, 2] - pts[:, 0], K[1, 1] * Xc[:, 1] / z + K[1, 2] - pts[:, 1])
    err[~(z > 1e-9)] = np.inf
    return err


def _rt(rvec: NDArray[np.floating] | cv2.typing.MatLike, tvec: NDArray[np.floating] | cv2.typing.MatLike) -> F64:
    """``T_cur_ref`` of OpenCV's rotation and translation vectors."""
    return se3_from_rt(np.asarray(cv2.Rodrigues(rvec)[0], dtype=np.float64), np.ravel(tvec))


def _vectors(T_cur_ref: F64) -> tuple[F64, F64]:
    """OpenCV's (rvec, tvec) of ``T_cur_ref``: the inverse of :func:`_rt`."""
    return np.asarray(cv2.Rodrigues(T_cur_ref[:3, :3])[0], dtype=np.float64), T_cur_ref[:3, 3].reshape(3, 1).copy()


def _refine_lm(X_ref: F64, pts: F64, K: F64, rvec: F64, tvec: F64) -> tuple[F64, F64]:
    r, t = cv2.solvePnPRefineLM(X_ref, pts, K, None, rvec, tvec)
    return np.asarray(r, dtype=np.float64), np.asarray(t, dtype=np.float64)


def _ransac(X_ref: F64, pts: F64, K: F64, config: PnPConfig) -> tuple[bool, F64, F64, NDArray[np.intp] | None]:
    """``solvePnPRansac`` with the configured solver; SQPnP refuses points of (near) zero spread with an
    exception (seen on triangulated monocular depth), and then the iterative solver gets them."""
    solvers = [config.solver] if config.solver is PnPSolver.ITERATIVE else [config.solver, PnPSolver.ITERATIVE]
    for solver in solvers:
        try:
            found, rvec, tvec, inl = cv2.solvePnPRansac(
                X_ref, pts, K, None, iterationsCount=config.iterations, reprojectionError=config.reprojection_px,
                confidence=config.confidence, flags=_SOLVERS[solver],
            )  # fmt: skip
        except cv2.error:
            continue
        kept = None if inl is None else np.asarray(inl, dtype=np.intp).ravel()
        return bool(found), np.asarray(rvec, dtype=np.float64), np.asarray(tvec, dtype=np.float64), kept
    return False, np.zeros(3), np.zeros(3), None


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
        found, rvec, tvec, inl = _ransac(X_ref[order], pts[order], K, config)
        if not found or inl is None:
            continue
        inl_orig = order[np.asarray(inl).ravel()]
        if subset.size < n:
            inl_orig = np.flatnonzero(_reprojection_px(X_ref, _rt(rvec, tvec), pts, K) < config.reprojection_px)
        if best is None or inl_orig.size > best[2].size:
            best = (rvec, tvec, inl_orig)
    if best is None:
        return PnPResult(None, 0, n, "PnP RANSAC found no pose")
    rvec, tvec, inl = best
    if inl.size < max(config.min_points, config.min_inlier_ratio * n):
        return PnPResult(None, int(inl.size), n, f"PnP supported by only {inl.size} of {n} points")
    if config.refine if refine is None else refine:
        rvec, tvec = _refine_lm(X_ref[inl], pts[inl], K, rvec, tvec)
    return PnPResult(se3_inverse(_rt(rvec, tvec)), int(inl.size), n)


def refine_pnp(
    T_ref_cur: F64, corr: Correspondences, depth_ref_hw: NDArray[np.floating], K: F64, config: PnPConfig
) -> F64:
    """Levenberg–Marquardt refinement of a PnP pose on the points it reprojects within the threshold."""
    X_ref, pts = _points(corr, depth_ref_hw, K)
    T_cur_ref = se3_inverse(T_ref_cur)
    inl = _reprojection_px(X_ref, T_cur_ref, pts, K) < config.reprojection_px
    if inl.sum() < max(config.min_points, 4):
        return T_ref_cur
    return se3_inverse(_rt(*_refine_lm(X_ref[inl], pts[inl], K, *_vectors(T_cur_ref))))


def pose_from_pnp_guided(
    T_guess_ref_cur: F64,
    corr: Correspondences,
    depth_ref_hw: NDArray[np.floating],
    K: F64,
    config: PnPConfig,
    refine_points: int,
) -> PnPResult | None:
    """PnP seeded by another motion (E+scale) instead of RANSAC: the points that motion reprojects within
    the threshold, LM on at most ``refine_points`` of them (evenly spread), the inliers recounted on all.
    None when the guess explains fewer than ``config.guided_min_inlier_ratio`` of the points: then the
    guess is no seed, and RANSAC (:func:`pose_from_pnp`) has to find PnP's own consensus."""
    X_ref, pts = _points(corr, depth_ref_hw, K)
    n = len(pts)
    if config.guided_min_inlier_ratio is None or n < max(config.min_points, 4):
        return None
    T_cur_ref = se3_inverse(T_guess_ref_cur)
    inl = np.flatnonzero(_reprojection_px(X_ref, T_cur_ref, pts, K) < config.reprojection_px)
    if inl.size < max(config.min_points, config.guided_min_inlier_ratio * n):
        return None
    pick = inl[spread_indices(inl.size, refine_points)]
    T_cur_ref = _rt(*_refine_lm(X_ref[pick], pts[pick], K, *_vectors(T_cur_ref)))
    inl = np.flatnonzero(_reprojection_px(X_ref, T_cur_ref, pts, K) < config.reprojection_px)
    return PnPResult(se3_inverse(T_cur_ref), int(inl.size), n)
