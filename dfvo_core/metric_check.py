"""Whether the metres are metres: evidence for a depth network's scale, per frame and per session.

Sensor depth (stereo, a depth camera) is metric by construction. A depth network's metres hold only for
cameras like the ones it learnt from, and nothing in its output says when they do not (indoors the
shipped KITTI network's depths are 13–40× too large). Its contract may name the heights above the ground
of its training cameras (``DepthSpec.camera_height_m``); then each frame looks for the ground in the
network's depth: the lower part of the image, back-projected and sampled on a grid, and a plane fitted by
trimmed least squares whose normal lies within ``max_tilt_deg`` of the camera's down axis. The camera's
height above it, against the training range, is the evidence (the scale the network's metres would need
is ``range / height``).

A session's verdict, from the median height of the last ``window`` frames that saw the ground:
``true`` when it lies within the training range widened by ``tolerance`` (and at least ``min_frames``
frames saw ground), ``false`` when it lies outside the range by more than ``2×``, else ``uncertain``
(too few frames with ground, or in between). A network without a height range is ``uncertain``
throughout; sensor depth is ``true``; no depth at all is ``false``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dfvo_core.config import DepthOrigin, MetricConfig
from dfvo_core.types import MetricVerdict

__all__ = ["GroundFit", "MetricEvidence", "MetricVerdict", "fit_ground", "judge"]

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class GroundFit:
    height_m: float  # the camera's distance to the ground plane, in the depth's metres
    tilt_deg: float  # angle between the plane's normal and the camera's down axis
    points: int  # grid samples within the trimmed fit


def fit_ground(depth_hw: NDArray[np.floating], K: F64, config: MetricConfig) -> GroundFit | None:
    """The ground plane under the camera in ``depth_hw`` (0 = invalid), or None when the lower image is
    no plane near the camera's down axis."""
    h, w = depth_hw.shape
    top = int(h * (1.0 - config.ground_rows))
    stride = max(1, round(float(np.sqrt((h - top) * w / 1200.0))))  # ~1200 samples of the lower image
    v, u = np.mgrid[top:h:stride, 0:w:stride]
    z = np.asarray(depth_hw[v, u], np.float64).ravel()
    ok = (z > 0) & np.isfinite(z)
    if ok.sum() < config.min_ground_points:
        return None
    z, u_, v_ = z[ok], u.ravel()[ok].astype(np.float64), v.ravel()[ok].astype(np.float64)
    pts = np.stack([(u_ - K[0, 2]) / K[0, 0] * z, (v_ - K[1, 2]) / K[1, 1] * z, z], 1)
    keep = np.ones(len(pts), bool)
    normal, offset = np.array([0.0, -1.0, 0.0]), 0.0
    for _ in range(4):  # trimmed least squares: refit on the 60 % of points nearest the plane
        centre = pts[keep].mean(0)
        _, _, vt = np.linalg.svd(pts[keep] - centre, full_matrices=False)
        normal = vt[2] if vt[2][1] < 0 else -vt[2]  # pointing up (camera y is down)
        offset = -float(normal @ centre)
        dist = np.abs(pts @ normal + offset)
        keep = dist <= np.partition(dist, int(0.6 * (len(dist) - 1)))[int(0.6 * (len(dist) - 1))]
    tilt = float(np.degrees(np.arccos(np.clip(-normal[1], -1.0, 1.0))))
    height = abs(offset)
    spread = float(np.median(np.abs(pts[keep] @ normal + offset)))
    if tilt > config.max_tilt_deg or not height > 0 or spread > 0.05 * height:
        return None
    return GroundFit(height, tilt, int(keep.sum()))


@dataclass(frozen=True)
class MetricEvidence:
    """What a session has seen so far (part of its state): the camera heights of the last frames that
    saw the ground, newest last."""

    heights_m: tuple[float, ...] = ()

    def add(self, fit: GroundFit | None, window: int) -> MetricEvidence:
        if fit is None:
            return self
        return MetricEvidence((*self.heights_m, fit.height_m)[-window:])


def judge(evidence: MetricEvidence, config: MetricConfig, has_depth: bool) -> tuple[MetricVerdict, float]:
    """(the session's verdict, the confidence of this frame's metric scale in [0, 1])."""
    if not has_depth:
        return MetricVerdict.FALSE, 0.0
    if config.origin is DepthOrigin.SENSOR:
        return MetricVerdict.TRUE, 1.0
    if config.camera_height_m is None or len(evidence.heights_m) < config.min_frames:
        return MetricVerdict.UNCERTAIN, 0.5
    lo, hi = config.camera_height_m
    height = float(np.median(evidence.heights_m))
    off = max(lo / height, height / hi, 1.0)  # 1: within the range; 2: twice outside it
    confidence = float(np.exp(-0.5 * (np.log(off) / np.log(config.tolerance)) ** 2))
    if off <= config.tolerance:
        return MetricVerdict.TRUE, confidence
    if off >= 2.0:
        return MetricVerdict.FALSE, confidence
    return MetricVerdict.UNCERTAIN, confidence
