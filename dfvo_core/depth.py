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
    d = np.array(depth_hw, dtype=np.float32)  # a copy; NaN and ±inf fail the range test below
    h, w = d.shape
    d[~((d > config.min_depth_m) & (d < config.max_depth_m))] = 0.0
    (r0, r1), (c0, c1) = config.crop
    d[: int(r0 * h)] = 0.0
    d[int(r1 * h) :] = 0.0
    d[:, : int(c0 * w)] = 0.0
    d[:, int(c1 * w) :] = 0.0
    return d
