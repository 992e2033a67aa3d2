"""Depth that comes with the frame (a depth camera, or TUM/KITTI-style 16-bit PNGs read by the caller)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from dfvo_core.frames import PreparedFrame

__all__ = ["SensorDepth"]


class SensorDepth:
    """Passes ``Frame.depth_m`` through (undistorted with the image); frames without depth give None."""

    name = "files"

    def depth(self, frame: PreparedFrame) -> NDArray[np.float32] | None:
        return frame.depth_native_m
