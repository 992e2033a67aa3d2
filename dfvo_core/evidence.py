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

from dfvo_core.parallax import rotation_compensated_flow_px
from dfvo_core.scale import sample_depth_bilinear, sample_depth_nearest
from dfvo_core.se3 import se3_inverse
from dfvo_core.triangulation import bearings_from_pixels
from dfvo_core.types import Correspondences

__all__ = ["MotionEvidence", "choose_motion", "score_motions", "translation_given_rotation"]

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


def _depth_errors(T_b_a_h44: F64, X_a: F64, kp_b: F64, K: F64) -> list[F64]:
    """Per hypothesis, the pixel distance between each lifted point moved into view b and its match
    there (points that land behind camera b are left out)."""
    Xb = X_a[None] @ T_b_a_h44[:, :3, :3].transpose(0, 2, 1) + T_b_a_h44[:, None, :3, 3]
    z = Xb[..., 2]
    front = z > 1e-6
    with np.errstate(divide="ignore", invalid="ignore"):
        x = K[0, 0] * Xb[..., 0] / z + K[0, 2]
        y = K[1, 1] * Xb[..., 1] / z + K[1, 2]
    err = np.hypot(x - kp_b[:, 0], y - kp_b[:, 1])
    return [e[f] for e, f in zip(err, front, strict=True)]


def _flow_errors(T_ref_cur_h44: F64, corr: Correspondences, K: F64) -> F64:
    """(H,N) Sampson distance of every correspondence to each motion's epipolar geometry (a motion
    without translation: where its rotation alone moves the cur points)."""
    R, t = T_ref_cur_h44[:, :3, :3], T_ref_cur_h44[:, :3, 3]
    tx = np.zeros_like(R)
    tx[:, 0, 1], tx[:, 0, 2], tx[:, 1, 2] = -t[:, 2], t[:, 1], -t[:, 0]
    tx -= tx.transpose(0, 2, 1)
    K_inv = np.linalg.inv(K)
    F = K_inv.T @ (tx @ R) @ K_inv  # (H,3,3), F maps cur pixels to ref epipolar lines
    m_cur = np.column_stack([corr.kp_cur_n2, np.ones(len(corr))])
    m_ref = np.column_stack([corr.kp_ref_n2, np.ones(len(corr))])
    Fm_cur = m_cur[None] @ F.transpose(0, 2, 1)  # rows: F m_cur
    Ftm_ref = m_ref[None] @ F  # rows: Fᵀ m_ref
    num = (Fm_cur * m_ref).sum(axis=2) ** 2
    den = Fm_cur[..., 0] ** 2 + Fm_cur[..., 1] ** 2 + Ftm_ref[..., 0] ** 2 + Ftm_ref[..., 1] ** 2
    out: F64 = np.sqrt(num / np.maximum(den, 1e-300))
    for h in np.flatnonzero(np.linalg.norm(t, axis=1) < 1e-9):
        out[h] = rotation_compensated_flow_px(corr, R[h], K)
    return out


def score_motions(
    hypotheses: Mapping[Key, F64],
    corr: Correspondences,
    depth_ref_hw: NDArray[np.floating],
    depth_cur_hw: NDArray[np.floating] | None,
    K: F64,
    sigma_floor_px: float = 0.1,
    truncation: float = 3.0,
) -> dict[Key, MotionEvidence]:
    """:class:`MotionEvidence` of each ``T_ref_cur`` in ``hypotheses`` (all scored in one batch)."""
    keys = list(hypotheses)
    T_ref_cur = np.stack([np.asarray(hypotheses[k], dtype=np.float64) for k in keys])
    R_t = T_ref_cur[:, :3, :3].transpose(0, 2, 1)
    T_cur_ref = np.zeros_like(T_ref_cur)
    T_cur_ref[:, :3, :3] = R_t
    T_cur_ref[:, :3, 3] = -(R_t @ T_ref_cur[:, :3, 3, None])[..., 0]
    T_cur_ref[:, 3, 3] = 1.0
    flow = _flow_errors(T_ref_cur, corr, K)
    X_ref, to_cur = _lift(corr.kp_ref_n2, sample_depth_nearest(depth_ref_hw, corr.kp_ref_n2), corr.kp_cur_n2, K)
    depth = _depth_errors(T_cur_ref, X_ref, to_cur, K)
    if depth_cur_hw is not None:
        X_cur, to_ref = _lift(corr.kp_cur_n2, sample_depth_bilinear(depth_cur_hw, corr.kp_cur_n2), corr.kp_ref_n2, K)
        depth = [np.concatenate(p) for p in zip(depth, _depth_errors(T_ref_cur, X_cur, to_ref, K), strict=True)]
    flow_med = np.median(flow, axis=1) if flow.shape[1] else np.full(len(keys), np.inf)
    depth_med = np.array([np.median(e) if e.size else np.inf for e in depth])
    sigma_flow = max(1.4826 * float(flow_med.min()), sigma_floor_px)
    sigma_depth = max(1.4826 * float(depth_med.min()), sigma_floor_px)

    def term(e: F64, sigma: float) -> float:
        return float(np.minimum((e / sigma) ** 2, truncation**2).mean()) if e.size else truncation**2

    return {
        key: MotionEvidence(
            term(flow[h], sigma_flow) + term(depth[h], sigma_depth), float(flow_med[h]), float(depth_med[h]),
            int(depth[h].size),
        )
        for h, key in enumerate(keys)
    }  # fmt: skip


def choose_motion(scores: Mapping[Key, MotionEvidence], prefer: Key, margin: float) -> tuple[Key, str]:
    """The hypothesis the evidence supports: the lowest cost, where any but ``prefer`` must be lower by
    ``margin`` to win (a tie goes to ``prefer``). Returns it and the tally ``"<key> <cost>, …"`` that a
    frame's reason quotes."""
    best = min(scores, key=lambda k: (scores[k].cost + (0.0 if k == prefer else margin), k != prefer))
    return best, ", ".join(f"{k} {v.cost:.2f}" for k, v in scores.items())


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
    u, v = f[:, 0], f[:, 1]
    # rows: t_x − u·t_z = u·Y_z − Y_x and t_y − v·t_z = v·Y_z − Y_y, weighted by 1/depth (pixel units),
    # solved by their 3x3 normal equations
    b_x, b_y = u * Y[:, 2] - Y[:, 0], v * Y[:, 2] - Y[:, 1]
    w2 = 1.0 / np.maximum(Y[:, 2], 1e-6) ** 2
    to_px = np.sqrt(w2 * K[0, 0] * K[1, 1])
    keep_x = keep_y = np.ones(len(f), dtype=bool)
    t_c: F64 = np.zeros(3)
    for _ in range(2):
        if keep_x.sum() + keep_y.sum() < 6:
            return None
        wx, wy = w2 * keep_x, w2 * keep_y
        N = np.array([
            [wx.sum(), 0.0, -(wx * u).sum()],
            [0.0, wy.sum(), -(wy * v).sum()],
            [-(wx * u).sum(), -(wy * v).sum(), (wx * u * u).sum() + (wy * v * v).sum()],
        ])  # fmt: skip
        rhs = np.array([(wx * b_x).sum(), (wy * b_y).sum(), -(wx * u * b_x).sum() - (wy * v * b_y).sum()])
        try:
            t_c = np.linalg.solve(N, rhs)
        except np.linalg.LinAlgError:
            return None
        keep_x = np.abs(t_c[0] - u * t_c[2] - b_x) * to_px < threshold_px
        keep_y = np.abs(t_c[1] - v * t_c[2] - b_y) * to_px < threshold_px
    T_cur_ref = np.eye(4)
    T_cur_ref[:3, :3], T_cur_ref[:3, 3] = R_cur_ref, t_c
    return se3_inverse(T_cur_ref)
