"""One typed configuration tree whose defaults are the paper's reference model.

Defaults follow ``options/examples/default_configuration.yml`` of the reference implementation
(Zhan et al., ICRA 2020) except where a field's description says it improves on it (README: Where we
differ from the reference implementation: one MAGSAC run with the full K instead of five RANSAC runs
with fx only, a closed-form scale consensus instead of sklearn's RANSAC, correct grid cells).
``DfvoConfig.reference()`` restores the reference-style values that matter for speed and robustness,
for side-by-side benchmarks.
"""

from __future__ import annotations

import json
import tomllib
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from dfvo_core.errors import ConfigError
from dfvo_core.revisit_config import RevisitConfig
from dfvo_core.scale_config import ScaleConfig, ScaleMethod

__all__ = [
    "DepthConfig",
    "DfvoConfig",
    "EssentialConfig",
    "EssentialMethod",
    "GricSigma",
    "HomographyMethod",
    "ImageConfig",
    "KeypointConfig",
    "MapConfig",
    "ModelChoice",
    "PnPConfig",
    "PnPSolver",
    "ScaleConfig",
    "ScaleMethod",
    "SelectionMethod",
    "TrackingConfig",
    "TrackingMode",
    "ValidityMethod",
]


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


Crop = tuple[tuple[float, float], tuple[float, float]]


class ImageConfig(_Frozen):
    """Working resolution. ``height=None`` keeps the input's aspect ratio, rounded to a multiple of 32
    (KITTI 1226x370 → 640x192, TUM 640x480 → 640x480)."""

    width: int = Field(640, ge=32, le=4096)
    height: int | None = Field(None, ge=32, le=4096)

    def working_size(self, native_width: int, native_height: int) -> tuple[int, int]:
        if self.height is not None:
            return self.width, self.height
        h = max(32, round(self.width * native_height / native_width / 32) * 32)
        return self.width, h


class DepthConfig(_Frozen):
    """Validity of depth maps used for scale recovery and PnP (reference ``depth`` and ``crop``)."""

    min_depth_m: float = Field(0.0, ge=0.0)
    max_depth_m: float = Field(50.0, gt=0.0)
    crop: Crop = Field(
        ((0.3, 1.0), (0.0, 1.0)),
        description="(rows, cols) fractions of the image whose depth is used; the reference drops the top 30 %",
    )

    @model_validator(mode="after")
    def _check(self) -> DepthConfig:
        if self.min_depth_m >= self.max_depth_m:
            raise ValueError("min_depth_m must be below max_depth_m")
        for lo, hi in self.crop:
            if not 0.0 <= lo < hi <= 1.0:
                raise ValueError("crop fractions must satisfy 0 <= lo < hi <= 1")
        return self


class SelectionMethod(StrEnum):
    LOCAL_BEST_N = "local_best_n"
    GLOBAL_BEST_N = "global_best_n"
    UNIFORM = "uniform"


class KeypointConfig(_Frozen):
    """Correspondence selection from dense forward/backward flow (Zhan et al., ICRA 2020, §III)."""

    method: SelectionMethod = SelectionMethod.LOCAL_BEST_N
    num_points: int = Field(2000, ge=8)
    grid_rows: int = Field(10, ge=1)
    grid_cols: int = Field(10, ge=1)
    fb_threshold_px: float = Field(0.1, gt=0.0, description="max forward-backward inconsistency")
    min_valid_ratio: float = Field(0.1, ge=0.0, le=1.0, description="of num_points, else the frame fails")
    min_cell_ratio: float = Field(0.1, ge=0.0, le=1.0, description="of grid cells with a point, else fail")


class EssentialMethod(StrEnum):
    MAGSAC = "magsac"
    USAC = "usac"
    RANSAC = "ransac"


class ValidityMethod(StrEnum):
    GRIC = "gric"
    FLOW = "flow"
    NONE = "none"


class HomographyMethod(StrEnum):
    RHO = "rho"
    RANSAC = "ransac"


class GricSigma(StrEnum):
    FIXED = "fixed"
    AUTO = "auto"
    AUTO_WITHOUT_DEPTH = "auto_without_depth"
    AUTO_WITHOUT_SENSOR_DEPTH = "auto_without_sensor_depth"


class EssentialConfig(_Frozen):
    """Essential-matrix tracker (Zhan et al., ICRA 2020, §III)."""

    method: EssentialMethod = Field(
        EssentialMethod.MAGSAC, description="MAGSAC++ (ours, one run) or the reference's plain RANSAC"
    )
    threshold_px: float = Field(0.2, gt=0.0)
    confidence: float = Field(0.999, gt=0.0, lt=1.0)
    max_iterations: int = Field(1000, ge=1)
    repeat: int = Field(1, ge=1, description="independent runs; the reference uses 5")
    validity: ValidityMethod = ValidityMethod.GRIC
    gric_sigma_px: float = Field(0.8, gt=0.0, description="GRIC noise σ (the reference's fixed value), or its cap")
    gric_sigma: GricSigma = Field(
        GricSigma.AUTO_WITHOUT_SENSOR_DEPTH,
        description="fixed σ, σ estimated from the E residuals, estimated only when PnP has no depth, or "
        "estimated unless PnP has a sensor's depth (ours)",
    )
    gric_sigma_min_px: float = Field(0.1, gt=0.0)
    homography_threshold_px: float = Field(1.0, gt=0.0)
    homography_method: HomographyMethod = Field(
        HomographyMethod.RHO, description="robust H fit for GRIC: RHO (ours, ~5x faster) or RANSAC"
    )
    homography_points: int | None = Field(
        None, ge=8, description="fit H on this many evenly spread points (GRIC still scores all; None: all)"
    )
    flow_threshold_px: float = Field(5.0, ge=0.0, description="mean flow needed with validity=flow")
    min_cheirality_ratio: float = Field(0.1, ge=0.0, le=1.0)


class PnPSolver(StrEnum):
    ITERATIVE = "iterative"
    SQPNP = "sqpnp"


class PnPConfig(_Frozen):
    """PnP on the reference frame's depth (Zhan et al., ICRA 2020, §III)."""

    iterations: int = Field(100, ge=1)
    reprojection_px: float = Field(1.0, gt=0.0)
    confidence: float = Field(0.99, gt=0.0, lt=1.0)
    repeat: int = Field(1, ge=1, description="independent runs; the reference uses 5")
    min_points: int = Field(6, ge=4)
    min_inlier_ratio: float = Field(0.1, ge=0.0, le=1.0, description="else PnP counts as failed")
    refine: bool = Field(True, description="Levenberg–Marquardt refinement on the inliers (ours)")
    guided_min_inlier_ratio: float | None = Field(
        0.5, gt=0.0, le=1.0, description="in the per-frame competition, PnP starts from E+scale when that explains "
        "this share of the points (LM, no RANSAC; ours); else, or None, RANSAC"
    )
    solver: PnPSolver = Field(
        PnPSolver.SQPNP,
        description="RANSAC's pose solver: SQPnP (ours, ~2x faster, then refined by LM) or OpenCV's default "
        "iterative one (the reference: EPnP samples, LM on the inliers)",
    )
    ransac_points: int | None = Field(
        None, ge=8, description="RANSAC on this many evenly spread points, inliers counted on all (None: all; "
        "500 is ~2x faster but measured less accurate on TUM fr1/xyz, 0.0136 → 0.0154 m)"
    )


class TrackingMode(StrEnum):
    HYBRID = "hybrid"
    ESSENTIAL = "essential"
    PNP = "pnp"


class ModelChoice(StrEnum):
    EVIDENCE = "evidence"
    FALLBACK = "fallback"


class TrackingConfig(_Frozen):
    """Decision logic between trackers (Zhan et al., ICRA 2020, §III) and our additions."""

    mode: TrackingMode = TrackingMode.HYBRID
    choice: ModelChoice = Field(
        ModelChoice.EVIDENCE,
        description="with metric depth in auto mode: E+scale and PnP compete on depth support every frame "
        "(ours), or PnP runs only when E fails (the reference)",
    )
    evidence_px: float = Field(1.0, gt=0.0, description="inlier bound of the depth translation given E's rotation")
    evidence_sigma_floor_px: float = Field(0.1, gt=0.0, description="least noise σ of the flow and depth residuals")
    evidence_truncation: float = Field(5.0, gt=0.0, description="residuals count at most this many σ")
    evidence_points: int = Field(500, ge=8, description="correspondences the motions are scored on (evenly spread)")
    evidence_margin: float = Field(
        0.3, ge=0.0, description="E+scale keeps the frame unless another motion's cost is lower by this much"
    )
    max_direction_sigma_deg: float = Field(
        5.0, gt=0.0, description="E's translation direction is not used when its standard error exceeds this"
    )
    no_motion_flow_px: float = Field(
        0.25, ge=0.0, description="median flow below this is reported as no motion (0 disables; ours)"
    )
    rotation_fallback: bool = Field(
        True, description="fit a pure rotation when E is rejected and PnP has no depth (ours)"
    )


class DepthOrigin(StrEnum):
    SENSOR = "sensor"  # stereo or a depth camera: metric by construction
    NETWORK = "network"  # a depth network: metric only as far as the evidence says (dfvo_core.metric_check)


class MetricConfig(_Frozen):
    """Whether the scale is metres (``dfvo_core.metric_check``). ``dfvo run`` and the service set the
    origin and the heights from the depth source (a network's contract names its cameras' heights)."""

    origin: DepthOrigin = Field(DepthOrigin.SENSOR, description="where the depth comes from")
    camera_height_m: tuple[float, float] | None = Field(
        None, description="heights above the ground of the cameras a depth network learnt from"
    )
    tolerance: float = Field(1.25, gt=1.0, description="the height range widened by this factor still agrees")
    window: int = Field(30, ge=1, description="frames with ground whose median height is judged")
    min_frames: int = Field(5, ge=1, description="frames with ground before a network's metres are judged")
    ground_rows: float = Field(0.4, gt=0.0, le=1.0, description="the lower share of the image searched for ground")
    max_tilt_deg: float = Field(20.0, gt=0.0, le=90.0, description="ground normal within this of the down axis")
    min_ground_points: int = Field(200, ge=10, description="valid depth samples needed to fit the ground")

    @model_validator(mode="after")
    def _check(self) -> MetricConfig:
        if self.camera_height_m is not None and not 0 < self.camera_height_m[0] <= self.camera_height_m[1]:
            raise ValueError("camera_height_m is a range (low, high) of positive heights")
        return self


class MapConfig(_Frozen):
    """The local map and its windowed bundle adjustment (``dfvo_core.local_map``); it needs depth (a
    sensor's or a network's) to start its points from."""

    enabled: bool | Literal["auto"] = Field(
        "auto", description="keep a local map and adjust its window at each keyframe; auto: on for a depth "
        "camera's images (RGB-D), off for stereo, a depth network and no depth, by measurement (README: The local "
        "map); `dfvo run` and the service decide auto from the session's depth, a tracker built directly takes "
        "auto as off"
    )
    bundle_adjustment: bool = Field(True, description="adjust the window at each keyframe (off: tracks only)")
    window: int = Field(6, ge=2, le=30, description="keyframes in the adjusted window (the oldest is fixed)")
    keyframe_parallax_px: float = Field(12.0, gt=0.0, description="median track motion since the last keyframe")
    parallax_without_rotation: bool = Field(
        False, description="the keyframe parallax less the rotation's share (a turn alone takes no keyframe)"
    )
    keyframe_min_tracked_ratio: float = Field(0.6, ge=0.0, le=1.0, description="of the last keyframe's points")
    keyframe_max_gap: int = Field(10, ge=1, description="frames after which a keyframe is taken anyway")
    grid: tuple[Annotated[int, Field(ge=1, le=64)], Annotated[int, Field(ge=1, le=64)]] = Field(
        (8, 16), description="(rows, cols) of the cells new points are seeded in"
    )
    points_per_cell: int = Field(3, ge=1, le=32)
    max_points: int = Field(250, ge=20, le=2000, description="tracked points at most (new ones fill up to it)")
    max_map_points: int = Field(
        1000, ge=20, le=10000, description="points in the window at most, untracked ones dropped oldest first "
        "(with max_points and window, bounds the checkpoint)"
    )
    fb_threshold_px: float = Field(1.0, gt=0.0, description="forward-backward inconsistency that ends a track")
    refine_tracks: bool = Field(True, description="refine each hop of a track by Lucas–Kanade on the images")
    seed_edge_margin_px: int = Field(
        4, ge=1, le=16, description="new points this far from a depth edge at least (a moving depth camera's edges "
        "lag its colour image by pixels, stereo's fatten; 2 px measured worse on TUM fr1/rpy, README: The local map)"
    )
    seed_fb_threshold_px: float | None = Field(
        None, gt=0.0, description="new points only where the flow into the keyframe was this consistent"
    )
    pixel_sigma_px: float = Field(0.7, gt=0.0, description="σ of a tracked point's position")
    depth_sigma_sensor: float = Field(0.03, gt=0.0, description="relative σ of a sensor's depth (RGB-D, stereo)")
    sensor_flat_depth_m: float = Field(
        5.0, gt=0.0, description="beyond this a sensor's relative σ grows with depth (stereo, RGB-D: σ ∝ z²)"
    )
    depth_at_every_keyframe: bool = Field(
        True, description="a point's depth prior in every keyframe that sees it (else only where it was seeded)"
    )
    depth_sigma_network: float = Field(0.15, gt=0.0, description="relative σ of a depth network's depth")
    odometry_prior: bool = Field(False, description="the tracker's motion between keyframes as a prior")
    odometry_sigma_rel: float = Field(0.05, gt=0.0, description="its translation's σ, relative to its length")
    odometry_sigma_deg: float = Field(0.5, gt=0.0, description="its rotation's σ")
    huber_sigma: float = Field(2.0, gt=0.0, description="the robust cost's scale, σ (huber: linear beyond it)")
    robust_loss: Literal["huber", "cauchy"] = Field(
        "huber", description="the adjustment's robust cost; cauchy (redescending) for stereo on driving, where wrong "
        "tracks otherwise bend the window, huber for a depth camera (README: The local map)"
    )
    max_evaluations: int = Field(6, ge=1, description="of the residuals, per adjustment")
    track_on_map: bool = Field(True, description="refine each frame's pose on the map points it sees")
    previous_frame_points: float = Field(0.25, ge=0.0, le=4.0, description="the previous frame's points, carried by "
        "the flow, joined to that refinement, as a share of the map's points (0: none; README: The local map)")
    map_gate_px: float = Field(4.0, gt=0.0, description="reprojection within which a map point counts at first")
    min_points: int = Field(30, ge=6, description="map points a frame must see to be refined on them")
    revisit: RevisitConfig = RevisitConfig()

    @property
    def on(self) -> bool:
        """The map runs (``enabled`` true; auto left undecided is off)."""
        return self.enabled is True


class DfvoConfig(_Frozen):
    image: ImageConfig = ImageConfig()
    depth: DepthConfig = DepthConfig()
    keypoints: KeypointConfig = KeypointConfig()
    essential: EssentialConfig = EssentialConfig()
    scale: ScaleConfig = ScaleConfig()
    pnp: PnPConfig = PnPConfig()
    tracking: TrackingConfig = TrackingConfig()
    metric: MetricConfig = MetricConfig()
    map: MapConfig = MapConfig()
    seed: int = 4869

    @classmethod
    def reference(cls) -> DfvoConfig:
        """The reference implementation's behaviour where it differs from our defaults."""
        return cls(
            essential=EssentialConfig(
                method=EssentialMethod.RANSAC,
                repeat=5,
                confidence=0.99,
                gric_sigma=GricSigma.FIXED,
                homography_method=HomographyMethod.RANSAC,
            ),
            scale=ScaleConfig(method=ScaleMethod.RANSAC, relative_sigma=0.0),
            pnp=PnPConfig(
                repeat=5, refine=False, min_inlier_ratio=0.0, solver=PnPSolver.ITERATIVE, guided_min_inlier_ratio=None
            ),
            tracking=TrackingConfig(no_motion_flow_px=0.0, rotation_fallback=False, choice=ModelChoice.FALLBACK),
        )

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DfvoConfig:
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise ConfigError(f"invalid configuration: {exc}") from exc

    @classmethod
    def from_file(cls, path: str | Path) -> DfvoConfig:
        """Load a ``.toml`` or ``.json`` file holding any subset of the tree."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise ConfigError(f"cannot read config {path}: {exc}") from exc
        try:
            data = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
        except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
            raise ConfigError(f"cannot parse config {path}: {exc}") from exc
        return cls.from_dict(data)

    def merged(self, overrides: dict[str, Any]) -> DfvoConfig:
        """A copy with a nested dict of overrides applied key by key."""
        return DfvoConfig.from_dict(_deep_merge(self.model_dump(mode="json"), overrides))


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out
