"""Metric depth from a rectified stereo pair by semi-global block matching: ``z = fx·B / disparity``."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from dfvo_core.errors import InvalidInputError
from dfvo_core.frames import PreparedFrame, to_gray

__all__ = ["StereoDepth"]


class StereoDepth:
    """SGBM on the native-resolution rectified pair (more disparity precision than the working size)."""

    name = "stereo"

    def __init__(
        self,
        baseline_m: float,
        num_disparities: int = 128,
        block_size: int = 5,
        min_disparity_px: float = 12.0,
    ) -> None:
        if not baseline_m > 0:
            raise InvalidInputError(f"stereo baseline must be positive, got {baseline_m}")
        self.baseline_m = baseline_m
        # Small disparities are biased (sub-pixel locking): on KITTI 06, depth beyond 30 m reads ~2.7 %
        # long against ground-truth triangulation, which leaks into the scale. Keep disparities above this.
        self.min_disparity_px = min_disparity_px
        self._sgbm = cv2.StereoSGBM_create(  # type: ignore[attr-defined]
            minDisparity=0,
            numDisparities=num_disparities,
            blockSize=block_size,
            P1=8 * block_size**2,
            P2=32 * block_size**2,
            disp12MaxDiff=1,
            uniquenessRatio=10,
            speckleWindowSize=100,
            speckleRange=2,
            mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
        )

    def depth(self, frame: PreparedFrame) -> NDArray[np.float32] | None:
        if frame.right_native is None:
            raise InvalidInputError("stereo depth needs a right image with every frame")
        raw = self._sgbm.compute(to_gray(frame.image_native), to_gray(frame.right_native))
        disp = np.asarray(raw, dtype=np.float32) / np.float32(16.0)
        depth = np.zeros_like(disp)
        ok = disp >= self.min_disparity_px
        depth[ok] = (float(frame.camera_native.fx) * float(self.baseline_m)) / disp[ok].astype(np.float64)
        return depth
