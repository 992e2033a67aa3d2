"""Typed values passed between the stages of the tracker.

Every array field states its shape and frame. Pixel coordinates are (x, y) at the working resolution.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "Correspondences",
    "FlowPair",
    "FrameResult",
    "ScaleSource",
    "StageClock",
    "TrackingMethod",
    "TrackingState",
    "spread_indices",
]

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


class TrackingMethod(StrEnum):
    """How a frame's relative pose was obtained."""

    INITIAL = "initial"  # first frame of a session: identity
    ESSENTIAL = "essential"  # essential matrix + scale from depth (or ground truth / unknown)
    PNP = "pnp"  # PnP on the reference frame's depth
    ROTATION_ONLY = "rotation_only"  # pure rotation fit: E rejected and no depth for PnP
    NO_MOTION = "no_motion"  # flow below the no-motion threshold: identity
    CONSTANT_MOTION = "constant_motion"  # correspondences failed: previous motion repeated
    ESSENTIAL_ROTATION = "essential_rotation"  # E's rotation, translation from the reference depth
    ROTATION_DEPTH = "rotation_depth"  # E rejected: a rotation fit, the reference depth's translation (new last)


class TrackingState(StrEnum):
    INITIALISING = "initialising"
    TRACKING = "tracking"
    LOST = "lost"  # the pose is extrapolated (constant motion), not measured


class ScaleSource(StrEnum):
    DEPTH = "depth"  # triangulated vs. current-frame depth
    PNP = "pnp"  # metric through PnP on the reference depth
    GROUND_TRUTH = "ground_truth"  # translation length given by the caller (--gt-scale)
    PREVIOUS = "previous"  # no depth this frame: previous scale kept
    RELATIVE = "relative"  # monocular: scale carried from frame to frame by triangulated depth (not metric)
    UNKNOWN = "unknown"  # monocular without depth: unit translation per essential frame
    NONE = "none"  # no translation (no motion, pure rotation, first frame)

    @property
    def in_units(self) -> bool:
        """The translation has a consistent length (metric, or the monocular trajectory's own unit)."""
        return self not in (ScaleSource.NONE, ScaleSource.PREVIOUS)


class MetricVerdict(StrEnum):
    """Whether a session's translations are metres (``dfvo_core.metric_check``)."""

    TRUE = "true"  # metres: sensor depth, ground-truth lengths, or a network whose metres the evidence confirms
    UNCERTAIN = "uncertain"  # a network's metres, with no evidence either way (yet)
    FALSE = "false"  # not metres: relative or unknown scale, or evidence against the network's metres


@dataclass(frozen=True)
class FlowPair:
    """Dense optical flow between ref (frame k−1) and cur (frame k), in working-resolution pixels.

    ``forward_hw2[y, x]`` moves ref pixel (x, y) to cur; ``backward_hw2`` moves cur pixels to ref.
    """

    forward_hw2: F32
    backward_hw2: F32


def spread_indices(n: int, at_most: int) -> NDArray[np.intp]:
    """Every k-th of ``range(n)``, k the smallest step that keeps at most ``at_most`` of them."""
    return np.arange(0, n, max(1, -(-n // max(at_most, 1))))


@dataclass(frozen=True)
class Correspondences:
    """Selected ref↔cur pixel pairs: ``kp_ref_n2`` (N,2), ``kp_cur_n2`` (N,2), ``score_n`` (N,) fb error px."""

    kp_ref_n2: F64
    kp_cur_n2: F64
    score_n: F64

    def __len__(self) -> int:
        return int(self.kp_ref_n2.shape[0])

    def spread(self, at_most: int) -> Correspondences:
        """At most ``at_most`` of them, evenly spread over the (grid-ordered) list."""
        return self.subset(spread_indices(len(self), at_most))

    def subset(self, mask_or_index: NDArray[np.bool_] | NDArray[np.intp]) -> Correspondences:
        return Correspondences(
            self.kp_ref_n2[mask_or_index], self.kp_cur_n2[mask_or_index], self.score_n[mask_or_index]
        )


@dataclass(frozen=True)
class FrameResult:
    """What the tracker did with one frame. Expected failures are reported here, never raised."""

    frame_index: int
    timestamp: float | None
    T_w_cur: F64  # (4,4) camera-to-world pose of this frame
    T_ref_cur: F64  # (4,4) motion from the previous frame, cur → ref
    method: TrackingMethod
    state: TrackingState
    scale: float | None  # metres per unit of essential-matrix translation, if it applies
    scale_source: ScaleSource
    # with the scale filter ([scale] relative_sigma): the depth network's scale and the one the last frame's
    # triangulation carried, which ``scale`` combines
    scale_network: float | None = None
    scale_relative: float | None = None
    num_correspondences: int = 0
    num_essential_inliers: int = 0
    num_cheirality: int = 0
    num_pnp_inliers: int = 0
    num_scale_inliers: int = 0
    median_flow_px: float | None = None
    gric_e: float | None = None
    gric_h: float | None = None
    t_sigma_deg: float | None = None  # standard error of E's translation direction
    parallax_px: float | None = None  # median rotation-compensated flow of E's inliers
    evidence_cost: float | None = None  # the chosen motion's cost when the models competed (dfvo_core.evidence)
    reason: str | None = None  # why this model was chosen, or why a fallback was taken
    # the session's verdict on its metres after this frame, this frame's confidence in it, and the
    # camera's height above the ground this frame saw (dfvo_core.metric_check); None: not judged
    metric_verdict: MetricVerdict | None = None
    scale_confidence: float | None = None
    ground_height_m: float | None = None
    # the local map (dfvo_core.local_map): this frame became a keyframe; map points it sees; on a
    # keyframe, the window's free keyframes (this one included) as its adjustment left them, as
    # (frame index, T_w_kf (4,4)), oldest first
    keyframe: bool = False
    map_points: int = 0
    map_bytes: int = 0  # the local map's arrays in the state after this frame (its part of the checkpoint)
    revisited_keyframe: int | None = None  # the older keyframe whose points this keyframe's adjustment found again
    revisions: tuple[tuple[int, F64], ...] = field(default=(), repr=False, compare=False)
    timings_ms: dict[str, float] = field(default_factory=dict)
    # the selected ref↔cur correspondences in the working image's pixels (None on a first frame)
    correspondences: Correspondences | None = field(default=None, repr=False, compare=False)

    def diagnostics(self) -> dict[str, int | float | str | None]:
        """Counts, scores and the fallback reason, by name (what a per-frame log or response carries)."""
        return {
            "correspondences": self.num_correspondences,
            "essential_inliers": self.num_essential_inliers,
            "cheirality": self.num_cheirality,
            "pnp_inliers": self.num_pnp_inliers,
            "scale_inliers": self.num_scale_inliers,
            "evidence_cost": self.evidence_cost,
            "median_flow_px": self.median_flow_px,
            "gric_e": self.gric_e,
            "gric_h": self.gric_h,
            "t_sigma_deg": self.t_sigma_deg,
            "parallax_px": self.parallax_px,
            "scale_confidence": self.scale_confidence,
            "ground_height_m": self.ground_height_m,
            "scale_network": self.scale_network,
            "scale_relative": self.scale_relative,
            "revisited_keyframe": self.revisited_keyframe,
            "reason": self.reason,
        }

    @property
    def metric(self) -> bool:
        """True when the translation is in metres: depth, PnP or ground-truth scale, and, where the session
        was judged, a ``true`` verdict (a depth network's metres off its training cameras are not)."""
        in_metres = self.scale_source in (ScaleSource.DEPTH, ScaleSource.PNP, ScaleSource.GROUND_TRUTH)
        return in_metres and self.metric_verdict in (None, MetricVerdict.TRUE)


class StageClock:
    """Collects wall-clock milliseconds per named stage (kept outside the math)."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.ms[name] = self.ms.get(name, 0.0) + (time.perf_counter() - start) * 1e3
