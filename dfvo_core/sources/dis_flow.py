"""OpenCV DIS optical flow (Kroeger et al., ECCV 2016), forward and backward."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from dfvo_core.frames import to_gray
from dfvo_core.types import FlowPair

__all__ = ["DisFlow"]

# name → (OpenCV preset, finest pyramid scale or None for the preset's own). "fine" is OpenCV's
# medium preset refined down to full resolution (its finest scale is 1, i.e. half resolution):
# on KITTI 07 it lowers the mean rotation error by ~15 % for ~2.5x the time.
_PRESETS: dict[str, tuple[int, int | None]] = {
    "ultrafast": (cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, None),
    "fast": (cv2.DISOPTICAL_FLOW_PRESET_FAST, None),
    "medium": (cv2.DISOPTICAL_FLOW_PRESET_MEDIUM, None),
    "fine": (cv2.DISOPTICAL_FLOW_PRESET_MEDIUM, 0),
}


class DisFlow:
    """Dense inverse search flow on grey images; ``preset`` is one of ultrafast, fast, medium, fine."""

    name = "dis"

    def __init__(self, preset: str = "medium") -> None:
        if preset not in _PRESETS:
            raise ValueError(f"unknown DIS preset {preset!r}; choose from {sorted(_PRESETS)}")
        self.preset = preset
        base, finest = _PRESETS[preset]
        self._dis = cv2.DISOpticalFlow_create(base)  # type: ignore[attr-defined]
        if finest is not None:
            self._dis.setFinestScale(finest)

    def _flow(self, a: NDArray[np.uint8], b: NDArray[np.uint8]) -> NDArray[np.float32]:
        return np.asarray(self._dis.calc(a, b, None), dtype=np.float32)

    def flow_pair(self, image_ref: NDArray[np.uint8], image_cur: NDArray[np.uint8]) -> FlowPair:
        ref, cur = to_gray(image_ref), to_gray(image_cur)
        return FlowPair(self._flow(ref, cur), self._flow(cur, ref))
