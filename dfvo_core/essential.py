"""Rotation and translation direction from the essential matrix (Zhan et al., ICRA 2020, §III; README: Where we differ).

One MAGSAC++ run with the full camera matrix by default (the reference runs plain RANSAC five times
with fx only), GRIC against a homography, and a vectorised cheirality test over the inliers.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from dfvo_core.config import (
    DepthOrigin,
    EssentialConfig,
    EssentialMethod,
    GricSigma,
    HomographyMethod,
    ValidityMethod,
)
from dfvo_core.model_selection import (
    fundamental_from_essential,
    gric,
    homography_sampson_sq,
    sampson_sq,
)
from dfvo_core.parallax import DirectionEvidence, direction_evidence
from dfvo_core.triangulation import bearings_from_pixels, depths_from_two_views
from dfvo_core.types import Correspondences, spread_indices

__all__ = ["EssentialResult", "pose_from_essential"]

F64 = NDArray[np.float64]

_METHODS = {
    EssentialMethod.MAGSAC: cv2.USAC_MAGSAC,
    EssentialMethod.USAC: cv2.USAC_DEFAULT,
    EssentialMethod.RANSAC: cv2.RANSAC,
}
_H_METHODS = {HomographyMethod.RHO: cv2.RHO, HomographyMethod.RANSAC: cv2.RANSAC}
_EVIDENCE_POINTS = 500  # inliers the translation direction's standard error is computed on


@dataclass(frozen=True)
class EssentialResult:
    """``R_ref_cur`` (3,3) and unit ``t_ref_cur`` (3,), or ``failure`` set and both None."""

    R_ref_cur: F64 | None
    t_ref_cur: F64 | None
    inlier_mask_n: NDArray[np.bool_]  # E inliers in front of both cameras
    num_inliers: int
    num_cheirality: int
    gric_e: float | None
    gric_h: float | None
    failure: str | None
    evidence: DirectionEvidence | None = None  # how well the inliers fix t's direction (on success)


def _find_essential(kp_cur: F64, kp_ref: F64, K: F64, config: EssentialConfig) -> tuple[F64, NDArray[np.bool_]] | None:
    E, mask = cv2.findEssentialMat(
        kp_cur,
        kp_ref,
        K,
        method=_METHODS[config.method],
        prob=config.confidence,
        threshold=config.threshold_px,
        maxIters=config.max_iterations,
    )
    if E is None or E.shape[0] < 3 or mask is None:
        return None
    return E[:3].astype(np.float64), mask.ravel().astype(bool)


def gric_sigma_px(e_sq: F64, config: EssentialConfig, fallback_depth: DepthOrigin | None) -> float:
    """Noise level σ for GRIC: the reference's fixed 0.8 px, or a robust estimate from the E residuals.

    Torr's GRIC assumes σ is known. With accurate flow (σ ≈ 0.05 px at 640x192) a fixed 0.8 px makes a
    homography win on clearly translating frames. Where PnP on a sensor's metric depth can take over, that
    caution pays (small-baseline E is worse than PnP on exact depth: the synthetic hand-held scenes, TUM
    fr1/xyz). On a depth network's it does not: its errors tilt PnP's translation more than a small
    baseline tilts E's direction (KITTI 07 starting off, the VAMR checkerboard; README: How the tracker
    chooses its model). So by default σ is estimated, ``1.4826·median|e|`` clipped to
    ``[gric_sigma_min_px, gric_sigma_px]``, unless ``fallback_depth`` (the depth PnP would use; None: none)
    is a sensor's; ``auto_without_depth`` keeps it fixed for any depth, as before.
    """
    mode = config.gric_sigma
    fixed = mode is GricSigma.FIXED or (
        fallback_depth is not None
        and (mode is GricSigma.AUTO_WITHOUT_DEPTH
             or (mode is GricSigma.AUTO_WITHOUT_SENSOR_DEPTH and fallback_depth is DepthOrigin.SENSOR))
    )  # fmt: skip
    if fixed:
        return config.gric_sigma_px
    sigma = 1.4826 * float(np.sqrt(np.median(e_sq)))
    return float(np.clip(sigma, config.gric_sigma_min_px, config.gric_sigma_px))


def _gric_scores(
    E: F64, H: F64 | None, e_sq: F64, corr: Correspondences, config: EssentialConfig,
    fallback_depth: DepthOrigin | None,
) -> tuple[float, float]:
    """(GRIC of E, of H) over all correspondences; ``e_sq``: their squared Sampson distances to E."""
    sigma = gric_sigma_px(e_sq, config, fallback_depth)
    gric_e = gric(e_sq, sigma, d=3, k=5)
    if H is None:
        return gric_e, float("inf")
    h_sq = homography_sampson_sq(H, corr.kp_cur_n2, corr.kp_ref_n2)
    return gric_e, gric(h_sq, sigma, d=2, k=8)


def _decompose_with_cheirality(
    E: F64, corr: Correspondences, inliers: NDArray[np.bool_], K: F64
) -> tuple[F64, F64, NDArray[np.bool_]]:
    """Pick the (R, t) of the four decompositions with the most points in front of both cameras.

    Unlike ``recoverPose`` no distance cap is applied: on small baselines almost every point is
    beyond OpenCV's 50 baselines, yet the wrong rotation of the twisted pair still puts nearly all of
    them behind a camera, and for the sign of t the far points' random signs cancel out.
    """
    R1, R2, t = (np.asarray(m, dtype=np.float64) for m in cv2.decomposeEssentialMat(E))
    f_ref = bearings_from_pixels(corr.kp_ref_n2, K)
    f_cur = bearings_from_pixels(corr.kp_cur_n2, K)
    best: tuple[F64, F64, NDArray[np.bool_]] | None = None
    for R in (R1, R2):
        # the depths are linear in t: -t flips both signs (parallel rays stay +inf, in front of both)
        z_ref, z_cur = depths_from_two_views(f_ref, f_cur, R, t.ravel())
        parallel = np.isposinf(z_ref) & np.isposinf(z_cur)
        for sign, good in (
            (1.0, inliers & (z_ref > 0) & (z_cur > 0)),
            (-1.0, inliers & (((z_ref < 0) & (z_cur < 0)) | parallel)),
        ):
            if best is None or good.sum() > best[2].sum():
                best = (R.astype(np.float64), (sign * t.ravel()).astype(np.float64), good)
    assert best is not None
    return best


def pose_from_essential(
    corr: Correspondences,
    K: F64,
    config: EssentialConfig,
    rng: np.random.Generator,
    fallback_depth: DepthOrigin | None = None,
) -> EssentialResult:
    """Estimate ``T_ref_cur`` up to scale. ``rng`` shuffles the points between repeated runs;
    ``fallback_depth`` says where the metric depth comes from that PnP could take over with (None: no such
    depth); it sets GRIC's σ."""
    n = len(corr)
    none_mask = np.zeros(n, dtype=bool)

    def fail(
        reason: str, inl: int = 0, chei: int = 0, ge: float | None = None, gh: float | None = None
    ) -> EssentialResult:
        return EssentialResult(None, None, none_mask, inl, chei, ge, gh, reason)

    if n <= 10:
        return fail(f"too few correspondences for E ({n})")
    H: F64 | None = None
    if config.validity is ValidityMethod.GRIC:
        fit = corr if config.homography_points is None else corr.spread(config.homography_points)
        H_found, _ = cv2.findHomography(
            fit.kp_cur_n2,
            fit.kp_ref_n2,
            _H_METHODS[config.homography_method],
            config.homography_threshold_px,
            confidence=0.99,
        )
        H = None if H_found is None else np.asarray(H_found, dtype=np.float64)
    best: tuple[F64, NDArray[np.bool_], F64] | None = None  # E, its inliers, its squared Sampson distances
    best_scores: tuple[float, float] | None = None
    valid_runs = 0
    for run in range(config.repeat):
        order = rng.permutation(n) if run > 0 or config.repeat > 1 else np.arange(n)
        found = _find_essential(corr.kp_cur_n2[order], corr.kp_ref_n2[order], K, config)
        if found is None:
            continue
        E, mask_shuffled = found
        mask = np.empty(n, dtype=bool)
        mask[order] = mask_shuffled
        e_sq = sampson_sq(fundamental_from_essential(E, K), corr.kp_cur_n2, corr.kp_ref_n2)
        if config.validity is ValidityMethod.GRIC:
            scores = _gric_scores(E, H, e_sq, corr, config, fallback_depth)
            valid_runs += scores[1] > scores[0]
        elif config.validity is ValidityMethod.FLOW:
            mean_flow = float(np.linalg.norm(corr.kp_cur_n2 - corr.kp_ref_n2, axis=1).mean())
            valid_runs += mean_flow > config.flow_threshold_px
            scores = (float("nan"), float("nan"))
        else:
            valid_runs += 1
            scores = (float("nan"), float("nan"))
        if best is None or mask.sum() > best[1].sum():
            best, best_scores = (E, mask, e_sq), scores
    if best is None:
        return fail("essential-matrix estimation found no model")
    E, inliers, e_sq = best
    gric_e, gric_h = (None, None) if best_scores is None or np.isnan(best_scores[0]) else best_scores
    num_inliers = int(inliers.sum())
    if valid_runs <= config.repeat / 2:
        why = "GRIC prefers a homography" if config.validity is ValidityMethod.GRIC else "flow too small for E"
        return fail(why, num_inliers, 0, gric_e, gric_h)
    R, t, front = _decompose_with_cheirality(E, corr, inliers, K)
    num_front = int(front.sum())
    if num_front <= config.min_cheirality_ratio * n:
        return fail(f"cheirality: only {num_front} of {n} points in front", num_inliers, num_front, gric_e, gric_h)
    t = t / np.linalg.norm(t)
    sigma = float(np.clip(1.4826 * np.sqrt(np.median(e_sq)), config.gric_sigma_min_px, 2.0))
    inliers_idx = np.flatnonzero(front)
    sample = inliers_idx[spread_indices(inliers_idx.size, _EVIDENCE_POINTS)]  # the information scales back up
    evidence = direction_evidence(corr.subset(sample), R, t, K, sigma, inliers_idx.size / sample.size)
    return EssentialResult(R, t, front, num_inliers, num_front, gric_e, gric_h, None, evidence)
