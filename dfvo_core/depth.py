"""Depth-map validity: crop and range mask (README: What it does, CNN depth)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from dfvo_core.config import DepthConfig
from dfvo_core.errors import InvalidInputError

__all__ = ["valid_depth"]


def valid_depth(depth_hw: NDArray[np.floating], config: DepthConfig) -> NDArray[np.float32]:
    """(H,W) float32 metres with 0 wherever depth is outside the crop box or ``(min, max)``; NaN → 0."""
    if depth_hw.ndim != 2 or depth_hw.size == 0:
        raise InvalidInputError(f"depth must be a non-empty (H,W) array, got shape {depth_hw.shape}")
    d = np.nan_to_num(np.asarray(depth_hw, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    h, w = d.shape
    (r0, r1), (c0, c1) = config.crop
    keep = np.zeros((h, w), dtype=bool)
    keep[int(r0 * h) : int(r1 * h), int(c0 * w) : int(c1 * w)] = True
    keep &= (d > config.min_depth_m) & (d < config.max_depth_m)
    return np.where(keep, d, np.float32(0.0))
