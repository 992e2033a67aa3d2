"""Options of the scale recovery (:mod:`dfvo_core.scale`); ``[scale]``."""

from __future__ import annotations

from enum import StrEnum

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["ScaleConfig", "ScaleMethod"]


class ScaleMethod(StrEnum):
    CONSENSUS = "consensus"
    RANSAC = "ransac"


class ScaleConfig(BaseModel):
    """Scale from triangulated vs. current-frame depth (Zhan et al., ICRA 2020, §III: scale recovery)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    method: ScaleMethod = Field(
        ScaleMethod.CONSENSUS, description="deterministic closed-form consensus, or sklearn-style RANSAC"
    )
    ratio_threshold: float = Field(0.1, gt=0.0, lt=1.0, description="inlier if |1 − s·z_tri/z_depth| < this")
    min_points: int = Field(10, ge=3)
    ransac_trials: int = Field(100, ge=1)
    relative_sigma: float = Field(
        0.01,
        ge=0.0,
        description="with a depth network (ours): the scale carried from the last frame by its triangulated "
        "depth joins the network's in a filter on log scale, with this σ a frame; 0: the network's alone, "
        "as the reference (README: The scale filter)",
    )
    network_sigma: float = Field(
        0.03, gt=0.0, description="σ of a depth network's scale in one frame (log), for the filter above"
    )
    network_gate_sigma: float = Field(
        2.0, gt=0.0, description="the network's scale counts as at most this many σ from the carried one (Huber)"
    )
    relative_min_parallax_deg: float = Field(
        1.0, gt=0.0, description="for the filter, the last frame's depth only where its rays meet at this angle "
        "or more (a lower bound keeps noise-shortened depths: the relative scale shrinks)",
    )
    relative_depth_stride: int = Field(
        2, ge=1, le=4, description="for the filter, the last frame's depth at every N-th pixel of every N-th row "
        "(its time and checkpoint bytes / N²; a point reads the nearest)",
    )
