"""Two-view triangulation along bearing rays, vectorised (midpoint method).

For ``T_ref_cur = [R | t]`` a point seen along bearings ``f_ref`` and ``f_cur`` (normalised image
coordinates with z = 1) satisfies ``z_ref·f_ref ≈ z_cur·R·f_cur + t``; the two depths are the
least-squares solution of that 3x2 system.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["bearings_from_pixels", "depth_from_backward_flow", "depths_from_two_views", "rays_meet_at"]

F64 = NDArray[np.float64]


def bearings_from_pixels(kp_n2: F64, K: F64) -> F64:
    """(N,3) normalised coordinates ``K⁻¹ [x, y, 1]ᵀ`` (z = 1) with the full K."""
    x = (kp_n2[:, 0] - K[0, 2]) / K[0, 0]
    y = (kp_n2[:, 1] - K[1, 2]) / K[1, 1]
    return np.column_stack([x, y, np.ones_like(x)])


def depths_from_two_views(f_ref_n3: F64, f_cur_n3: F64, R_ref_cur: F64, t_ref_cur: F64) -> tuple[F64, F64]:
    """(z_ref, z_cur), each (N,): depths of the triangulated points in the ref and the cur camera.

    Rays that are (near) parallel get depth +inf along both views.
    """
    a = f_ref_n3
    b = -(f_cur_n3 @ R_ref_cur.T)
    t = np.asarray(t_ref_cur, dtype=np.float64).reshape(3)
    aa = np.einsum("ij,ij->i", a, a)
    ab = np.einsum("ij,ij->i", a, b)
    bb = np.einsum("ij,ij->i", b, b)
    at = a @ t
    bt = b @ t
    det = aa * bb - ab**2
    with np.errstate(divide="ignore", invalid="ignore"):
        z_ref = (bb * at - ab * bt) / det
        z_cur = (aa * bt - ab * at) / det
    parallel = np.abs(det) < 1e-12 * aa * bb
    z_ref[parallel] = np.inf
    z_cur[parallel] = np.inf
    return z_ref, z_cur


def rays_meet_at(f_ref_n3: F64, f_cur_n3: F64, R_ref_cur: F64, min_angle_deg: float) -> NDArray[np.bool_]:
    """(N,) whether each pair of bearings meets at ``min_angle_deg`` or more once the cur ray is rotated into
    the ref camera (the parallax a triangulation needs)."""
    rotated = f_cur_n3 @ R_ref_cur.T
    norms = np.linalg.norm(rotated, axis=1) * np.linalg.norm(f_ref_n3, axis=1)
    meets: NDArray[np.bool_] = np.einsum("ij,ij->i", rotated, f_ref_n3) < np.cos(np.radians(min_angle_deg)) * norms
    return meets


def depth_from_backward_flow(
    backward_hw2: NDArray[np.float32],
    consistent_hw: NDArray[np.bool_],
    K: F64,
    T_ref_cur: F64,
    min_parallax_deg: float = 0.3,
    stride: int = 1,
) -> NDArray[np.float32]:
    """(H,W) depth of every cur pixel whose backward flow is consistent, triangulated with ``T_ref_cur``.

    Used without a depth sensor: the map carries the trajectory's (relative) scale to the next frame.
    Pixels whose rays meet at less than ``min_parallax_deg`` are left 0 (their depth is mostly noise).
    ``stride`` > 1: only every stride-th pixel of every stride-th row, as a (⌈H/stride⌉, ⌈W/stride⌉) map, and
    ``consistent_hw`` is given at those pixels only (:func:`dfvo_core.correspondences.backward_consistent`).
    """
    ys, xs = np.nonzero(consistent_hw)
    h, w = consistent_hw.shape
    out_ys, out_xs = ys, xs
    ys, xs = ys * stride, xs * stride
    kp_cur = np.column_stack([xs, ys]).astype(np.float64)
    kp_ref = kp_cur + backward_hw2[ys, xs].astype(np.float64)
    f_cur = bearings_from_pixels(kp_cur, K)
    f_ref = bearings_from_pixels(kp_ref, K)
    R, t = T_ref_cur[:3, :3], T_ref_cur[:3, 3]
    z_ref, z_cur = depths_from_two_views(f_ref, f_cur, R, t)
    ok = (z_cur > 0) & (z_ref > 0) & np.isfinite(z_cur) & rays_meet_at(f_ref, f_cur, R, min_parallax_deg)
    out = np.zeros((h, w), dtype=np.float32)
    out[out_ys[ok], out_xs[ok]] = z_cur[ok]
    return out
