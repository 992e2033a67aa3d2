"""Depth and flow sources: the seam between the geometry core and whatever measures depth and flow.

Each is a one-method protocol; CNN (ONNX) sources live outside the core and satisfy the same protocol.
"""

from dfvo_core.sources.base import DepthSource, FlowSource
from dfvo_core.sources.dis_flow import DisFlow
from dfvo_core.sources.file_depth import SensorDepth
from dfvo_core.sources.stereo_depth import StereoDepth

__all__ = ["DepthSource", "DisFlow", "FlowSource", "SensorDepth", "StereoDepth"]
