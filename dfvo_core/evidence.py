"""Which metric motion the flow and the depth support: the hypotheses of one frame (E+scale, PnP, E's
rotation with the depth's translation) scored on the same correspondences (README: How the tracker
chooses its model).

Each motion ``T_ref_cur`` is judged by two kinds of residual:

* **flow**: the Sampson distance of every correspondence to the epipolar geometry of the motion's
  rotation and translation direction (no depth involved; a motion without translation is judged by its
  rotation-compensated flow instead);
* **depth**: where each correspondence's ref point, lifted by the ref depth, lands in cur, and where
  its cur point, lifted by the cur depth, lands in ref, against where the flow put it.

Each kind is measured in units of its own noise: σ is the smallest robust spread (1.4826·median) that
any of the hypotheses reaches on it, floored. The cost of a motion is the mean of ``min((e/σ)², c²)``
over both kinds (lower wins). Accurate depth (a sensor, exact synthetic depth) has a small σ and its
residuals tell the motions apart; a network's depth, with errors of several pixels, has a large σ and
leaves the choice to the flow, where the essential matrix is at home. With little parallax every
translation direction fits the flow about equally well, so the depth decides: a frame that cannot fix
a translation direction does not take it from E.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from dfvo_core.model_selection import fundamental_from_essential, sampson_sq
from dfvo_core.parallax import rotation_compensated_flow_px
from dfvo_core.scale import sample_depth_bilinear, sample_depth_nearest
from dfvo_core.se3 import se3_inverse
from dfvo_core.triangulation import bearings_from_pixels
from dfvo_core.types import Correspondences

__all__ = ["MotionEvidence", "score_motions", "translation_given_rotation"]

F64 = NDArray[np.float64]
Key = TypeVar("Key")


@dataclass(frozen=True)
class MotionEvidence:
    cost: float  # mean truncated squared residual in noise units, flow and depth together (lower wins)
    flow_px: float  # median epipolar (Sampson) distance
    depth_px: float  # median depth prediction error
    depth_checked: int  # depth predictions made (points with valid depth, in front of the other camera)


def _lift(kp_a: F64, z_a: F64, kp_b: F64, K: F64) -> tuple[F64, F64]:
    """(points of view a with valid depth (M,3), their matches in view b (M,2))."""
    ok = z_a > 0
    return bearings_from_pixels(kp_a[ok], K) * z_a[ok, None], kp_b[ok]


def _depth_errors(T_b_a: F64, X_a: F64, kp_b: F64, K: F64) -> F64:
    Xb = X_a @ T_b_a[:3, :3].T + T_b_a[:3, 3]
    front = Xb[:, 2] > 1e-6
    Xb = Xb[front]
    x = K[0, 0] * Xb[:, 0] / Xb[:, 2] + K[0, 2]
    y = K[1, 1] * Xb[:, 1] / Xb[:, 2] + K[1, 2]
    out: F64 = np.hypot(x - kp_b[front, 0], y - kp_b[front, 1])
    return out


def _flow_errors(T_ref_cur: F64, corr: Correspondences, K: F64) -> F64:
    R, t = T_ref_cur[:3, :3], T_ref_cur[:3, 3]
    if np.linalg.norm(t) < 1e-9:  # no translation: where R alone moves the cur points
        return rotation_compensated_flow_px(corr, R, K)
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return np.sqrt(sampson_sq(fundamental_from_essential(tx @ R, K), corr.kp_cur_n2, corr.kp_ref_n2))


def score_motions(
    hypotheses: Mapping[Key, F64],
    corr: Correspondences,
    depth_ref_hw: NDArray[np.floating],
    depth_cur_hw: NDArray[np.floating] | None,
    K: F64,
    sigma_floor_px: float = 0.1,
    truncation: float = 3.0,
) -> dict[Key, MotionEvidence]:
    """:class:`MotionEvidence` of each ``T_ref_cur`` in ``hypotheses``."""
    X_ref, to_cur = _lift(corr.kp_ref_n2, sample_depth_nearest(depth_ref_hw, corr.kp_ref_n2), corr.kp_cur_n2, K)
    lifted_cur = None
    if depth_cur_hw is not None:
        lifted_cur = _lift(corr.kp_cur_n2, sample_depth_bilinear(depth_cur_hw, corr.kp_cur_n2), corr.kp_ref_n2, K)
    flow, depth = {}, {}
    for key, T in hypotheses.items():
        flow[key] = _flow_errors(T, corr, K)
        parts = [_depth_errors(se3_inverse(T), X_ref, to_cur, K)]
        if lifted_cur is not None:
            parts.append(_depth_errors(T, *lifted_cur, K))
        depth[key] = np.concatenate(parts)
    flow_med = {k: float(np.median(e)) for k, e in flow.items()}
    depth_med = {k: float(np.median(e)) if e.size else float("inf") for k, e in depth.items()}
    sigma_flow = max(1.4826 * min(flow_med.values()), sigma_floor_px)
    sigma_depth = max(1.4826 * min(depth_med.values()), sigma_floor_px)

    def term(e: F64, sigma: float) -> float:
        return float(np.minimum((e / sigma) ** 2, truncation**2).mean()) if e.size else truncation**2

    return {
        key: MotionEvidence(
            term(flow[key], sigma_flow) + term(depth[key], sigma_depth), flow_med[key], depth_med[key],
            int(depth[key].size),
        )
        for key in hypotheses
    }  # fmt: skip


def translation_given_rotation(
    R_ref_cur: F64, corr: Correspondences, depth_ref_hw: NDArray[np.floating], K: F64, threshold_px: float
) -> F64 | None:
    """``T_ref_cur`` with the rotation fixed and the translation from the ref depth: linear least
    squares on ``x_cur × (R_cur_ref·X_ref + t_cur_ref) = 0``, refitted once on the points within
    ``threshold_px``. None with fewer than 6 points of valid depth."""
    z = sample_depth_nearest(depth_ref_hw, corr.kp_ref_n2)
    ok = z > 0
    if ok.sum() < 6:
        return None
    R_cur_ref = R_ref_cur.T
    Y = (bearings_from_pixels(corr.kp_ref_n2[ok], K) * z[ok, None]) @ R_cur_ref.T
    f = bearings_from_pixels(corr.kp_cur_n2[ok], K)
    # rows: t_x − u·t_z = u·Y_z − Y_x and t_y − v·t_z = v·Y_z − Y_y, weighted by 1/depth (pixel units)
    one, zero = np.ones(len(f)), np.zeros(len(f))
    A = np.concatenate([np.column_stack([one, zero, -f[:, 0]]), np.column_stack([zero, one, -f[:, 1]])])
    b = np.concatenate([f[:, 0] * Y[:, 2] - Y[:, 0], f[:, 1] * Y[:, 2] - Y[:, 1]])
    w = np.tile(1.0 / np.maximum(Y[:, 2], 1e-6), 2)
    keep = np.ones(len(b), dtype=bool)
    t_c: NDArray[np.floating] = np.zeros(3)
    for _ in range(2):
        if keep.sum() < 6:
            return None
        t_c = np.linalg.lstsq(A[keep] * w[keep, None], b[keep] * w[keep], rcond=None)[0]
        residual_px = np.abs(A @ t_c - b) * w * np.sqrt(K[0, 0] * K[1, 1])
        keep = residual_px < threshold_px
    T_cur_ref = np.eye(4)
    T_cur_ref[:3, :3], T_cur_ref[:3, 3] = R_cur_ref, t_c
    return se3_inverse(T_cur_ref)
