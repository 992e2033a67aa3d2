"""The scale filter: a depth network's scale, frame by frame, steadied by the scale the last frame's triangulation
carries (``[scale] relative_sigma``; README: The scale filter).

A depth network errs by a scale of its own in every frame. The last frame's depth, triangulated from its flow
in trajectory units, compared with this frame's triangulation at the same pixels, carries the previous scale
without that error (but with a little drift of its own). The two meet in a Kalman filter on ``log s``: the
carried scale predicts this frame's with the last variance plus ``relative_sigma²``, the network's measures it
with ``network_sigma²``, and the innovation is bounded at ``network_gate_sigma`` of its σ (Huber), so that a
network's outlier frame moves it little.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dfvo_core.scale import depth_pairs_for_scale, scale_from_median_ratio
from dfvo_core.scale_config import ScaleConfig
from dfvo_core.triangulation import bearings_from_pixels, depth_from_backward_flow, rays_meet_at
from dfvo_core.types import Correspondences

__all__ = ["FilteredScale", "carried_depth", "filter_scale", "relative_scale", "scale_through_filter", "wide_enough"]

F64 = NDArray[np.float64]
F16_MAX = float(np.finfo(np.float16).max)


@dataclass(frozen=True)
class FilteredScale:
    """One frame's scale after the filter, and what it knows for the next frame."""

    scale: float  # metres per unit of this frame's essential-matrix translation
    log_var: float  # the variance of log(scale) after this frame
    relative: float | None  # the carried scale that joined the network's; None: the network's alone


def relative_scale(inliers: Correspondences, R_ref_cur: F64, t_ref_cur: F64, K: F64,
                   depth_prev_hw: NDArray[np.floating], config: ScaleConfig) -> float | None:  # fmt: skip
    """The scale the last frame's triangulated depth (``depth_prev_hw``, every ``relative_depth_stride``-th
    pixel) gives this frame's unit translation: the median depth ratio where both triangulations' rays meet at
    ``relative_min_parallax_deg`` (None: too few such points)."""
    z_tri, z_prev = depth_pairs_for_scale(inliers, R_ref_cur, t_ref_cur, K, depth_prev_hw, in_ref=True,
                                          min_parallax_deg=config.relative_min_parallax_deg,
                                          ref_stride=config.relative_depth_stride)  # fmt: skip
    return scale_from_median_ratio(z_tri, z_prev, config.min_points).scale


def filter_scale(scale_network: float, relative: float | None, prior_log_var: float | None,
                 config: ScaleConfig) -> FilteredScale:  # fmt: skip
    """This frame's scale from the network's and the carried one (the network's alone without either the
    carried scale or the last variance)."""
    measured_var = config.network_sigma**2
    if relative is None or prior_log_var is None:
        return FilteredScale(scale_network, measured_var, None)
    prior_var = prior_log_var + config.relative_sigma**2
    gain = prior_var / (prior_var + measured_var)
    log_prior = float(np.log(relative))
    bound = config.network_gate_sigma * float(np.sqrt(prior_var + measured_var))  # Huber on the innovation
    log_scale = log_prior + gain * float(np.clip(np.log(scale_network) - log_prior, -bound, bound))
    return FilteredScale(float(np.exp(log_scale)), (1.0 - gain) * prior_var, relative)


def scale_through_filter(scale_network: float, inliers: Correspondences, R_ref_cur: F64, t_ref_cur: F64, K: F64,
                         depth_prev_hw: NDArray[np.float16] | None, prior_log_var: float | None,
                         config: ScaleConfig) -> FilteredScale:  # fmt: skip
    """This frame's scale: the network's (metres per unit of ``t_ref_cur``, the unit translation of cur in ref)
    with the one the last frame's depth carries, where there is one (:func:`relative_scale`)."""
    relative = None
    if depth_prev_hw is not None and prior_log_var is not None:
        relative = relative_scale(inliers, R_ref_cur, t_ref_cur, K, depth_prev_hw, config)
    return filter_scale(scale_network, relative, prior_log_var, config)


def wide_enough(corr: Correspondences, R_ref_cur: F64, K: F64, config: ScaleConfig) -> bool:
    """Whether a tenth of the correspondences' rays meet at the filter's parallax: on driving most do; where
    fewer do (at 30 Hz in a hand), the next frame's carried scale came out of too few points or none, so its
    depth is not worth triangulating."""
    f_ref, f_cur = bearings_from_pixels(corr.kp_ref_n2, K), bearings_from_pixels(corr.kp_cur_n2, K)
    wide = rays_meet_at(f_ref, f_cur, R_ref_cur, config.relative_min_parallax_deg)
    return int(wide.sum()) > max(config.min_points, len(corr) // 10)


def carried_depth(backward_hw2: NDArray[np.float32], consistent_hw: NDArray[np.bool_], K: F64, T_ref_cur: F64,
                  config: ScaleConfig) -> NDArray[np.float16]:  # fmt: skip
    """This frame's depth for the next frame's carried scale: triangulated at every ``relative_depth_stride``-th
    pixel (``consistent_hw`` given at those pixels), in half precision (0.05 %), for the time and the bytes of
    a session's checkpoint."""
    depth = depth_from_backward_flow(backward_hw2, consistent_hw, K, T_ref_cur, config.relative_min_parallax_deg,
                                     config.relative_depth_stride)  # fmt: skip
    depth[depth > F16_MAX] = 0.0  # beyond float16 (a unit translation of millimetres): no depth, not infinity
    return depth.astype(np.float16)
