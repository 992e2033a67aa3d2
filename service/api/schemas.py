"""Request and response bodies, named by role; converted from core results in one place."""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy.spatial.transform import Rotation

from dfvo_core import FrameResult, Intrinsics, ScaleSource, TrackingMethod, TrackingState
from dfvo_core.types import MetricVerdict
from models.recipe import DepthKind, FlowKind

__all__ = [
    "CameraIn",
    "FramePublic",
    "Links",
    "PosePublic",
    "RelativePosePublic",
    "SessionCreate",
    "SessionPublic",
    "frame_poses_public",
    "pose_public",
    "result_to_public",
    "session_links",
]


class CameraIn(BaseModel):
    # strict: numbers only (an integer is a number; true, false and "500" are not)
    model_config = ConfigDict(extra="forbid", strict=True)

    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    width: int = Field(ge=32, le=8192)
    height: int = Field(ge=32, le=8192)
    distortion: list[float] = Field(default_factory=list, max_length=5, description="OpenCV k1 k2 p1 p2 k3")

    @classmethod
    def of(cls, cam: Intrinsics) -> CameraIn:
        """The request body's camera for a dataset's intrinsics, distortion included."""
        return cls(fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, width=cam.width, height=cam.height,
                   distortion=list(cam.distortion) if cam.is_distorted else [])  # fmt: skip


class SessionCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    camera: CameraIn
    model_set: str = Field("default", min_length=1, max_length=64, pattern=r"^[A-Za-z0-9._-]+$",
                           description="a server-side model set by name (GET /models lists them)")
    depth: DepthKind = Field(DepthKind.MODEL, description="model: the set's depth network; stereo: a right image with "
                             "every frame (multipart), with stereo_baseline_m; image: a depth image with every frame, "
                             "with depth_scale; none: monocular")
    flow: FlowKind = Field(FlowKind.MODEL, description="model: the set's flow (its network, or DIS medium); or DIS")
    stereo_baseline_m: float | None = Field(None, gt=0)
    depth_scale: float = Field(5000.0, gt=0, description="depth image value per metre (TUM: 5000)")
    working_width: int = Field(640, ge=64, le=4096)
    working_height: int | None = Field(None, ge=32, le=4096)
    tracker: dict[str, Any] = Field(default_factory=dict, description="overrides of the DfvoConfig tree")

    @model_validator(mode="after")
    def _check(self) -> SessionCreate:
        if self.depth is DepthKind.STEREO and self.stereo_baseline_m is None:
            raise ValueError("depth 'stereo' needs stereo_baseline_m")
        return self


class ErrorPublic(BaseModel):
    """Every error answer: a stable code and what went wrong (a list of fields for 422 invalid_parameters)."""

    error: str = Field(description="e.g. session_not_found, frame_out_of_order, store_unavailable")
    detail: str | list[dict[str, Any]]


_ERROR_TEXT = {
    400: "a body that cannot be parsed (not JSON, not UTF-8)",
    401: "no API key or a wrong one (`Authorization: Bearer <key>`)",
    404: "unknown session (never created, deleted or expired; another key's)",
    409: "frame out of order, or a KITTI export of a trajectory with gaps",
    413: "body larger than DFVO_MAX_BODY_BYTES",
    415: "not image/jpeg, image/png or multipart/form-data",
    422: "invalid parameters, or a corrupt or wrongly sized frame",
    429: "too many sessions or frames too fast (Retry-After)",
    503: "the store is unreachable, the session is busy or inference cannot run (Retry-After)",
}


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The error answers a route can give, for its OpenAPI entry."""
    return {code: {"model": ErrorPublic, "description": _ERROR_TEXT[code]} for code in codes}


class Links(BaseModel):
    self: str
    frames: str
    stream: str
    trajectory: str
    events: str = Field(description="server-sent events: the trajectory so far, then each new pose, resets")
    view: str = Field(description="the live viewer page")


def session_links(session_id: str) -> Links:
    base = f"/sessions/{session_id}"
    return Links(self=base, frames=f"{base}/frames", stream=f"{base}/stream", trajectory=f"{base}/trajectory",
                 events=f"{base}/events", view=f"{base}/view")  # fmt: skip


class PosePublic(BaseModel):
    T_w_c: list[list[float]] = Field(description="4x4 camera-to-world, row-major")
    translation: list[float]
    quaternion_xyzw: list[float]


class RelativePosePublic(BaseModel):
    T_ref_cur: list[list[float]] = Field(description="4x4, row-major: this frame's camera in the previous frame's")
    translation: list[float]
    quaternion_xyzw: list[float]


class RevisionPublic(BaseModel):
    frame_index: int
    T_w_c: list[list[float]] = Field(description="4x4 camera-to-world after the adjustment, row-major")


class FramePublic(BaseModel):
    session_id: str
    frame_index: int
    timestamp: float | None
    pose: PosePublic
    relative_pose: RelativePosePublic = Field(description="previous frame ← this frame (API 0.2: was T_w_c)")
    tracking_state: TrackingState
    method: TrackingMethod = Field(description="the model that gave the pose (diagnostics.reason says why)")
    scale: float | None
    scale_source: ScaleSource
    metric: bool = Field(description="the translation is metres: metric depth and, for a depth network, a true verdict")
    metric_verdict: MetricVerdict | None = Field(
        None, description="the session's verdict on its metres after this frame: true, uncertain (a network's "
        "metres with no evidence either way) or false; diagnostics.scale_confidence and ground_height_m are the "
        "evidence"
    )
    diagnostics: dict[str, Any]
    timings_ms: dict[str, float]
    keyframe: bool = Field(False, description="the local map (tracker option map.enabled) made this frame a keyframe")
    revisions: list[RevisionPublic] = Field(
        default_factory=list, description="on a keyframe: the window's keyframes (this one included, the fixed "
        "oldest not) as its windowed bundle adjustment left them, oldest first; GET trajectory?kind=refined "
        "applies them all"
    )
    replayed: bool = Field(False, description="true when this frame index was answered before (idempotent)")


class SessionPublic(BaseModel):
    id: str
    state: str
    frame_count: int
    last_frame_index: int | None
    last_pose: PosePublic | None
    camera: CameraIn
    model_set: str
    depth: DepthKind
    flow: FlowKind
    depth_source: str = Field(description="what measures depth: the network file, stereo-sgbm, depth-images or none")
    flow_source: str = Field(description="what measures flow: the network file or the DIS preset (dis, dis-fine, …)")
    cached_bytes: int = Field(0, description="arrays this replica keeps in memory for the session")
    links: Links


def pose_public(T_w_c: np.ndarray) -> PosePublic:
    q = Rotation.from_matrix(T_w_c[:3, :3]).as_quat()
    return PosePublic(T_w_c=T_w_c.round(12).tolist(), translation=T_w_c[:3, 3].tolist(), quaternion_xyzw=q.tolist())


def frame_poses_public(T_w_cur: np.ndarray, T_ref_cur: np.ndarray) -> tuple[PosePublic, RelativePosePublic]:
    """A frame's world and relative pose, in one rotation conversion (SciPy costs ~0.4 ms a call)."""
    q_w, q_rel = Rotation.from_matrix(np.stack([T_w_cur[:3, :3], T_ref_cur[:3, :3]])).as_quat()
    pose = PosePublic(T_w_c=T_w_cur.round(12).tolist(), translation=T_w_cur[:3, 3].tolist(),
                      quaternion_xyzw=q_w.tolist())  # fmt: skip
    relative = RelativePosePublic(T_ref_cur=T_ref_cur.round(12).tolist(), translation=T_ref_cur[:3, 3].tolist(),
                                  quaternion_xyzw=q_rel.tolist())  # fmt: skip
    return pose, relative


def result_to_public(session_id: str, r: FrameResult) -> FramePublic:
    pose, relative = frame_poses_public(r.T_w_cur, r.T_ref_cur)
    return FramePublic(
        session_id=session_id,
        frame_index=r.frame_index,
        timestamp=r.timestamp,
        pose=pose,
        relative_pose=relative,
        tracking_state=r.state,
        method=r.method,
        scale=r.scale,
        scale_source=r.scale_source,
        metric=r.metric,
        metric_verdict=r.metric_verdict,
        diagnostics=r.diagnostics(),
        timings_ms={k: round(v, 3) for k, v in r.timings_ms.items()},
        keyframe=r.keyframe,
        revisions=[RevisionPublic(frame_index=f, T_w_c=T.tolist()) for f, T in r.revisions],
    )
