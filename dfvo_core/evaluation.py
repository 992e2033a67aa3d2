"""Trajectory metrics with the KITTI odometry protocol as the DF-VO paper computes them (§3.1).

Poses are ``T_w_c`` 4x4 arrays in dicts keyed by frame index. Steps, in the reference evaluator's order:
1. re-anchor both trajectories at the first result frame f₀ (``P ← P_f₀⁻¹P``, ``G ← G_f₀⁻¹G`` for the
   result's frames only; ground-truth frames missing from the result stay as they are);
2. optional alignment of the result positions to the ground truth (scale, Umeyama 6/7 DoF);
3. t_err / r_err over segments of 100…800 m starting every 10 frames, pooled per sequence;
4. ATE (RMSE of position errors) and RPE (means over consecutive result entries).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from dfvo_core.errors import InvalidInputError

__all__ = ["Alignment", "OdometryMetrics", "aligned_positions", "evaluate_odometry", "umeyama_alignment"]

F64 = NDArray[np.float64]
Poses = dict[float, F64]


def _inv(T: F64) -> F64:
    """General 4x4 inverse, as the reference evaluator uses: stored poses are not exactly orthonormal,
    and a rigid inverse would change small rotation errors in the 4th digit."""
    return np.asarray(np.linalg.inv(T), dtype=np.float64)


SEGMENT_LENGTHS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
SEGMENT_STEP_FRAMES = 10


class Alignment(StrEnum):
    NONE = "none"
    SCALE = "scale"
    SIX_DOF = "6dof"
    SEVEN_DOF = "7dof"


@dataclass(frozen=True)
class OdometryMetrics:
    """t_err in %, r_err in deg/100 m (None when the path is shorter than 100 m), ATE in m, RPE in m/deg."""

    t_err: float | None
    r_err: float | None
    ate: float
    rpe_m: float | None
    rpe_deg: float | None
    rpe_deg_max: float | None  # the worst consecutive-pair rotation error
    num_segments: int
    num_frames: int
    path_length_m: float
    alignment: Alignment
    scale: float  # the alignment's scale (1 without scale alignment)

    def as_dict(self) -> dict[str, float | int | str | None]:
        return {
            "t_err": self.t_err,
            "r_err": self.r_err,
            "ate": self.ate,
            "rpe_m": self.rpe_m,
            "rpe_deg": self.rpe_deg,
            "rpe_deg_max": self.rpe_deg_max,
            "num_segments": self.num_segments,
            "num_frames": self.num_frames,
            "path_length_m": self.path_length_m,
            "alignment": str(self.alignment),
            "scale": self.scale,
        }


def umeyama_alignment(x_3n: F64, y_3n: F64, with_scale: bool) -> tuple[F64, F64, float]:
    """(R, t, c) minimising ``Σ‖yᵢ − (c·R·xᵢ + t)‖²`` (Umeyama 1991, eqs. 38–42; reflection fixed)."""
    if x_3n.shape != y_3n.shape or x_3n.shape[0] != 3 or x_3n.shape[1] < 2:
        raise InvalidInputError("alignment needs two (3,N) point sets with N >= 2")
    n = x_3n.shape[1]
    mean_x = x_3n.mean(axis=1)
    mean_y = y_3n.mean(axis=1)
    sigma_x = np.linalg.norm(x_3n - mean_x[:, None]) ** 2 / n  # eq. 36
    cov_xy = (y_3n - mean_y[:, None]) @ (x_3n - mean_x[:, None]).T / n  # eq. 38
    U, d, Vt = np.linalg.svd(cov_xy)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt  # eq. 40
    # eq. 42; a degenerate estimate (all positions equal) keeps scale 1
    c = float(np.trace(np.diag(d) @ S) / sigma_x) if with_scale and sigma_x > 1e-18 else 1.0
    t = mean_y - c * R @ mean_x  # eq. 41
    return R, t, c


def _rotation_error_rad(T: F64) -> float:
    d = 0.5 * (T[0, 0] + T[1, 1] + T[2, 2] - 1.0)
    return float(np.arccos(max(min(d, 1.0), -1.0)))


def _translation_error(T: F64) -> float:
    return float(np.linalg.norm(T[:3, 3]))


def _align(pred: Poses, gt: Poses, alignment: Alignment) -> tuple[Poses, float]:
    if alignment is Alignment.NONE:
        return pred, 1.0
    keys = list(pred)
    xyz_pred = np.array([pred[k][:3, 3] for k in keys]).T
    xyz_gt = np.array([gt[k][:3, 3] for k in keys]).T
    if alignment is Alignment.SCALE:
        scale = float(np.sum(xyz_gt * xyz_pred) / np.sum(xyz_pred**2))
        R, t = np.eye(3), np.zeros(3)
    else:
        R, t, scale = umeyama_alignment(xyz_pred, xyz_gt, with_scale=alignment is Alignment.SEVEN_DOF)
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = R, t
    out: Poses = {}
    for k in keys:
        P = pred[k].copy()
        P[:3, 3] *= scale
        out[k] = A @ P if alignment is not Alignment.SCALE else P
    return out, scale


def _segment_errors(gt: Poses, pred: Poses) -> list[tuple[float, float]]:
    """(t_err, r_err) per metre for every (start, length) segment both trajectories hold."""
    keys = sorted(gt)
    steps = [np.linalg.norm(gt[b][:3, 3] - gt[a][:3, 3]) for a, b in itertools.pairwise(keys)]
    dist = np.concatenate([[0.0], np.cumsum(steps)])
    errors = []
    for first in range(0, len(keys), SEGMENT_STEP_FRAMES):
        for length in SEGMENT_LENGTHS_M:
            beyond = np.flatnonzero(dist[first:] > dist[first] + length)
            if beyond.size == 0:
                continue
            last = first + int(beyond[0])
            if first not in pred or last not in pred:
                continue
            delta_gt = _inv(gt[keys[first]]) @ gt[keys[last]]
            delta_pred = _inv(pred[first]) @ pred[last]
            err = _inv(delta_pred) @ delta_gt
            errors.append((_translation_error(err) / length, _rotation_error_rad(err) / length))
    return errors


def _anchor_and_align(gt: Poses, pred: Poses, alignment: Alignment) -> tuple[Poses, Poses, float]:
    f0 = min(pred)
    P0_inv, G0_inv = _inv(pred[f0]), _inv(gt[f0])
    anchored = {k: P0_inv @ v for k, v in pred.items()}
    gt = dict(gt)
    for k in anchored:
        gt[k] = G0_inv @ gt[k]
    aligned, scale = _align(anchored, gt, alignment)
    return gt, aligned, scale


def aligned_positions(gt: Poses, pred: Poses, alignment: Alignment) -> tuple[F64, F64]:
    """(estimate, ground truth) camera centres (N,3) of the result frames, as the metrics see them."""
    gt, pred, _ = _anchor_and_align(gt, pred, alignment)
    keys = list(pred)
    return np.array([pred[k][:3, 3] for k in keys]), np.array([gt[k][:3, 3] for k in keys])


def evaluate_odometry(gt: Poses, pred: Poses, alignment: Alignment = Alignment.NONE) -> OdometryMetrics:
    """Metrics of ``pred`` against ``gt`` (both keyed by frame index; every pred key must be in gt).

    t_err/r_err follow the KITTI devkit (segments over all ground-truth frames, skipped where an end is not
    estimated); ATE, RPE and the path length cover the estimated frames only."""
    if len(pred) < 2:
        raise InvalidInputError("the estimate needs at least two poses")
    missing = [k for k in pred if k not in gt]
    if missing:
        raise InvalidInputError(f"{len(missing)} estimated frames have no ground truth (first: {missing[0]})")
    gt, pred, scale = _anchor_and_align(gt, pred, alignment)

    seg = _segment_errors(gt, pred)
    t_err = 100.0 * float(np.mean([s[0] for s in seg])) if seg else None
    r_err = float(np.degrees(np.mean([s[1] for s in seg]))) * 100.0 if seg else None

    keys = list(pred)
    pos_err = np.array([np.linalg.norm(gt[k][:3, 3] - pred[k][:3, 3]) for k in keys])
    ate = float(np.sqrt(np.mean(pos_err**2)))

    trans, rots = [], []
    for a, b in itertools.pairwise(keys):
        rel_err = _inv(_inv(gt[a]) @ gt[b]) @ (_inv(pred[a]) @ pred[b])
        trans.append(_translation_error(rel_err))
        rots.append(_rotation_error_rad(rel_err))
    # the ground-truth path over the estimated frames (a shorter estimate is not measured against all of it)
    gk = sorted(pred)
    path = float(sum(np.linalg.norm(gt[b][:3, 3] - gt[a][:3, 3]) for a, b in itertools.pairwise(gk)))
    return OdometryMetrics(
        t_err=t_err,
        r_err=r_err,
        ate=ate,
        rpe_m=float(np.mean(trans)),
        rpe_deg=float(np.degrees(np.mean(rots))),
        rpe_deg_max=float(np.degrees(np.max(rots))),
        num_segments=len(seg),
        num_frames=len(pred),
        path_length_m=path,
        alignment=alignment,
        scale=scale,
    )
