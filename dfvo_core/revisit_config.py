"""Options of the local map's return to older keyframes (:mod:`dfvo_core.revisit`); ``[map.revisit]``."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["RevisitConfig"]


class RevisitConfig(BaseModel):
    """When the camera comes back to where an older keyframe saw the scene, that keyframe's points are
    found again in the new keyframe (Lucas–Kanade from where its pose puts them) and join the window's
    adjustment, with the older keyframe held fixed: the drift since then is pulled back."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = Field(True, description="return to older keyframes (ours; README: The local map)")
    keyframes: int = Field(
        12,
        ge=2,
        le=64,
        description="keyframes kept to return to, the window's included; each keeps its working "
        "image (H·W bytes in the checkpoint) and its points; the most redundant leaves first",
    )
    max_distance_m: float = Field(0.15, gt=0.0, description="an older keyframe this close to the new one, at most")
    max_angle_deg: float = Field(12.0, gt=0.0, le=90.0, description="and looking this close to its direction")
    points: int = Field(400, ge=20, le=2000, description="points kept in each keyframe (gradient, away from edges)")
    adjust_points: int = Field(300, ge=10, le=2000, description="of those found again, joined to the adjustment")
    min_points: int = Field(50, ge=6, description="found again at least, else the older keyframe is not used")
    fb_threshold_px: float = Field(0.5, gt=0.0, description="Lucas–Kanade forward–backward disagreement, at most")
