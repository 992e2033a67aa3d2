"""The two protocols every depth and flow source satisfies."""

from __future__ import annotations

from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from dfvo_core.frames import PreparedFrame
from dfvo_core.types import FlowPair

__all__ = ["DepthSource", "FlowSource"]


class DepthSource(Protocol):
    """Metric depth of a frame, aligned with its undistorted image, at any resolution (0 = invalid)."""

    name: str

    def depth(self, frame: PreparedFrame) -> NDArray[np.float32] | None: ...


class FlowSource(Protocol):
    """Forward (ref→cur) and backward (cur→ref) flow between two working-size images."""

    name: str

    def flow_pair(self, image_ref: NDArray[np.uint8], image_cur: NDArray[np.uint8]) -> FlowPair: ...
