"""Metric scale of the essential-matrix translation from depth (Zhan et al., ICRA 2020, §III: scale recovery).

Points triangulated with ‖t‖ = 1 have depths ``z_tri`` in the cur camera; the depth map gives
``z_depth`` at the same pixels. The model is ``1 ≈ s·rᵢ`` with ``rᵢ = z_tri,i / z_depth,i``; inliers
satisfy ``|1 − s·rᵢ| < τ`` and the estimate is the least-squares refit ``s = Σrᵢ / Σrᵢ²`` on them.
The default consensus is exact and deterministic: in log space the inlier set of any s is a window
of fixed width over the sorted ``log(1/rᵢ)``, so a sweep finds the largest one (O(N log N)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dfvo_core.scale_config import ScaleConfig, ScaleMethod
from dfvo_core.triangulation import bearings_from_pixels, depths_from_two_views, rays_meet_at
from dfvo_core.types import Correspondences

__all__ = [
    "ScaleResult",
    "depth_pairs_for_scale",
    "sample_depth_bilinear",
    "sample_depth_nearest",
    "sample_depth_strided",
    "scale_from_depth_ratio",
    "scale_from_median_ratio",
]

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class ScaleResult:
    scale: float | None
    num_inliers: int
    num_candidates: int
    failure: str | None = None


def sample_depth_nearest(depth_hw: NDArray[np.floating], kp_n2: F64) -> F64:
    """(N,) depth at the nearest pixel of each keypoint; 0 outside the image (0 means invalid)."""
    h, w = depth_hw.shape
    xs = np.rint(kp_n2[:, 0]).astype(np.intp)
    ys = np.rint(kp_n2[:, 1]).astype(np.intp)
    inside = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
    out = np.zeros(len(kp_n2))
    out[inside] = depth_hw[ys[inside], xs[inside]]
    return out


def sample_depth_strided(depth_small: NDArray[np.floating], kp_n2: F64, stride: int) -> F64:
    """(N,) depth at each keypoint from a map of every ``stride``-th pixel of every ``stride``-th row: its nearest
    pixel there, the last row and column taking what lies beyond them. Halves round to even, so that the pixels
    between two of the map's fall to either side alike: rounding them all one way reads every other point a
    pixel lower on the image, and on a road that biased the carried scale (README: The scale filter)."""
    h, w = depth_small.shape
    xs = np.clip(np.rint(kp_n2[:, 0] / stride), 0, w - 1).astype(np.intp)
    ys = np.clip(np.rint(kp_n2[:, 1] / stride), 0, h - 1).astype(np.intp)
    out: F64 = depth_small[ys, xs].astype(np.float64)
    return out


def sample_depth_bilinear(depth_hw: NDArray[np.floating], kp_n2: F64, max_step: float = 0.1) -> F64:
    """(N,) depth at sub-pixel keypoints by bilinear interpolation of *inverse* depth.

    Inverse depth is affine in the image over a plane, so this is exact on piecewise-planar scenes
    away from edges. A point is invalid (0) unless its four neighbours have valid depth that differs
    by less than ``max_step`` (relative): no blending across depth edges. The reference truncates
    coordinates into a sparse map instead.
    """
    h, w = depth_hw.shape
    x, y = kp_n2[:, 0], kp_n2[:, 1]
    x0 = np.floor(x).astype(np.intp)
    y0 = np.floor(y).astype(np.intp)
    inside = (x0 >= 0) & (y0 >= 0) & (x0 < w - 1) & (y0 < h - 1)
    out = np.zeros(len(kp_n2))
    if not inside.any():
        return out
    xi, yi = x0[inside], y0[inside]
    fx, fy = x[inside] - xi, y[inside] - yi
    flat = depth_hw.ravel()
    i00 = yi * w + xi
    d00, d01 = flat[i00].astype(np.float64), flat[i00 + 1].astype(np.float64)
    d10, d11 = flat[i00 + w].astype(np.float64), flat[i00 + w + 1].astype(np.float64)
    lo = np.minimum(np.minimum(d00, d01), np.minimum(d10, d11))
    hi = np.maximum(np.maximum(d00, d01), np.maximum(d10, d11))
    valid = (lo > 0) & (hi < (1.0 + max_step) * lo)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = (1 - fy) * ((1 - fx) / d00 + fx / d01) + fy * ((1 - fx) / d10 + fx / d11)
        z = 1.0 / inv
    out[np.flatnonzero(inside)[valid]] = z[valid]
    return out


def depth_pairs_for_scale(
    corr: Correspondences,
    R_ref_cur: F64,
    t_ref_cur: F64,
    K: F64,
    depth_hw: NDArray[np.floating],
    in_ref: bool = False,
    min_parallax_deg: float = 0.0,
    ref_stride: int = 1,
) -> tuple[F64, F64]:
    """(z_tri, z_depth) at the correspondences where both are valid (> 0 and finite).

    By default ``depth_hw`` is the cur frame's (sampled at the sub-pixel cur points); with
    ``in_ref=True`` it is the ref frame's, read exactly at the integer ref points (or, on a map of every
    ``ref_stride``-th pixel, at the nearest one it has). Only rays that meet at ``min_parallax_deg`` or more
    count.
    """
    f_ref = bearings_from_pixels(corr.kp_ref_n2, K)
    f_cur = bearings_from_pixels(corr.kp_cur_n2, K)
    z_tri_ref, z_tri_cur = depths_from_two_views(f_ref, f_cur, R_ref_cur, t_ref_cur)
    if in_ref:
        sampled = sample_depth_nearest(depth_hw, corr.kp_ref_n2) if ref_stride == 1 else sample_depth_strided(
            depth_hw, corr.kp_ref_n2, ref_stride)  # fmt: skip
        z_tri, z_depth = z_tri_ref, sampled
    else:
        z_tri, z_depth = z_tri_cur, sample_depth_bilinear(depth_hw, corr.kp_cur_n2)
    ok = np.isfinite(z_tri) & (z_tri > 0) & (z_depth > 0)
    if min_parallax_deg > 0.0:
        ok &= rays_meet_at(f_ref, f_cur, R_ref_cur, min_parallax_deg)
    return z_tri[ok], z_depth[ok]


def _refit(r: F64, inliers: NDArray[np.bool_]) -> float:
    ri = r[inliers]
    return float(ri.sum() / np.dot(ri, ri))


def _consensus(r: F64, tau: float) -> NDArray[np.bool_]:
    u = np.sort(np.log(1.0 / r))
    width = np.log(1.0 + tau) - np.log(1.0 - tau)
    ends = np.searchsorted(u, u + width, side="left")
    counts = ends - np.arange(u.size)
    best = int(np.argmax(counts))
    centre = 0.5 * (u[best] + u[ends[best] - 1])
    # log s sits at the window centre shifted by the asymmetric bounds; test inliers in ratio space
    s = np.exp(centre + 0.5 * (np.log(1.0 - tau) + np.log(1.0 + tau)))
    inl: NDArray[np.bool_] = np.abs(1.0 - s * r) < tau
    return inl


def _ransac(r: F64, tau: float, trials: int, rng: np.random.Generator) -> NDArray[np.bool_]:
    best = np.zeros(r.size, dtype=bool)
    for _ in range(trials):
        sample = rng.choice(r.size, size=3, replace=False)
        s = _refit(r, np.isin(np.arange(r.size), sample))
        inl = np.abs(1.0 - s * r) < tau
        if inl.sum() > best.sum():
            best = inl
    return best


def scale_from_depth_ratio(z_tri_n: F64, z_depth_n: F64, config: ScaleConfig, rng: np.random.Generator) -> ScaleResult:
    """Robust ``s ≈ z_depth / z_tri``; ``scale=None`` with a reason when it cannot be trusted."""
    n = int(z_tri_n.size)
    if n <= config.min_points:
        return ScaleResult(None, 0, n, f"only {n} points with depth for scale")
    r = z_tri_n / z_depth_n
    tau = config.ratio_threshold
    if config.method is ScaleMethod.CONSENSUS:
        inliers = _consensus(r, tau)
    else:
        inliers = _ransac(r, tau, config.ransac_trials, rng)
    if inliers.sum() < 3:
        return ScaleResult(None, int(inliers.sum()), n, "no scale consensus")
    s = _refit(r, inliers)
    inliers = np.abs(1.0 - s * r) < tau  # one re-selection at the refined scale
    if inliers.sum() >= 3:
        s = _refit(r, inliers)
    return ScaleResult(s, int(inliers.sum()), n)


def scale_from_median_ratio(z_tri_n: F64, z_depth_n: F64, min_points: int) -> ScaleResult:
    """``s = median(z_depth / z_tri)``: for depths whose errors are wide but seldom gross (the last frame's
    triangulation against this frame's), where the densest window of the consensus is the noisier
    and the more biased estimate (measured: README, The scale filter)."""
    n = int(z_tri_n.size)
    if n <= min_points:
        return ScaleResult(None, 0, n, f"only {n} points with depth for scale")
    return ScaleResult(float(np.median(z_depth_n / z_tri_n)), n, n)
