"""dfvo_core: the DF-VO tracker as a pure library (NumPy, OpenCV, SciPy and pydantic only).

Imports point inward: nothing here imports the service, the model runtime, a web framework,
Redis or ONNX Runtime.
"""

from dfvo_core.camera import Intrinsics, Undistorter
from dfvo_core.config import DfvoConfig
from dfvo_core.errors import ConfigError, DfvoError, FrameOrderError, InvalidInputError, StateError
from dfvo_core.frames import Frame, FramePreparer, PreparedFrame
from dfvo_core.odometry import Measurement, OdometryState, VisualOdometry
from dfvo_core.state import TrackerState
from dfvo_core.tracker import FrameObservation, Tracker
from dfvo_core.types import (
    Correspondences,
    FlowPair,
    FrameResult,
    ScaleSource,
    TrackingMethod,
    TrackingState,
)

__all__ = [
    "ConfigError",
    "Correspondences",
    "DfvoConfig",
    "DfvoError",
    "FlowPair",
    "Frame",
    "FrameObservation",
    "FrameOrderError",
    "FramePreparer",
    "FrameResult",
    "Intrinsics",
    "InvalidInputError",
    "Measurement",
    "OdometryState",
    "PreparedFrame",
    "ScaleSource",
    "StateError",
    "Tracker",
    "TrackerState",
    "TrackingMethod",
    "TrackingState",
    "Undistorter",
    "VisualOdometry",
]
