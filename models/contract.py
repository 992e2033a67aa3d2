"""The model contract: what a depth or flow ONNX model must declare so that any model plugs in.

The contract is JSON stored in the ONNX file's metadata under ``dfvo.contract`` (or in a sidecar
``<model>.onnx.json``). Loading a model checks the contract against itself and against the graph's
inputs and outputs, and fails with a message naming the wrong field.

Kinds:
* ``depth``: one image in, one map out (sigmoid disparity as monodepth2, inverse depth, or metric depth);
* ``flow_pair``: two images in, forward flow of the first to the second out;
* ``flow_features`` + ``flow_decoder``: the same split in two graphs so that each frame's features are
  computed once and reused for both directions and the next frame (``decoder_file`` names the second).
"""

from __future__ import annotations

import json
from enum import StrEnum
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

__all__ = [
    "METADATA_KEY",
    "ChannelOrder",
    "ContractError",
    "DepthOutput",
    "DepthSpec",
    "FlowSpec",
    "InputSpec",
    "ModelContract",
    "ModelKind",
    "ResizeMode",
]

METADATA_KEY = "dfvo.contract"
CONTRACT_VERSION = 1


class ContractError(ValueError):
    """A model file does not meet the contract; the message names the field."""


class ModelKind(StrEnum):
    DEPTH = "depth"
    FLOW_PAIR = "flow_pair"
    FLOW_FEATURES = "flow_features"
    FLOW_DECODER = "flow_decoder"


class ChannelOrder(StrEnum):
    RGB = "RGB"
    BGR = "BGR"


class ResizeMode(StrEnum):
    BILINEAR_ALIGN_CORNERS = "bilinear_align_corners"  # DF-VO's flow input (F.interpolate, align_corners=True)
    LANCZOS = "lanczos"  # DF-VO's depth input (PIL LANCZOS)
    AREA = "area"


class DepthOutput(StrEnum):
    SIGMOID_DISPARITY = "sigmoid_disparity"  # monodepth2: 1/d = 1/max + (1/min − 1/max)·σ
    INVERSE_DEPTH = "inverse_depth"
    METRIC_DEPTH = "metric_depth"


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class InputSpec(_Frozen):
    """Image input: NCHW float32, ``(pixel·scale − mean) / std`` per channel."""

    width: int | None = Field(None, ge=32, description="fixed feed width; None = any multiple of 32")
    height: int | None = Field(None, ge=32)
    layout: str = Field("NCHW", pattern="^NCHW$")
    channel_order: ChannelOrder = ChannelOrder.RGB
    scale: float = Field(1.0 / 255.0, gt=0.0)
    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    resize: ResizeMode = ResizeMode.BILINEAR_ALIGN_CORNERS

    @model_validator(mode="after")
    def _check(self) -> InputSpec:
        if (self.width is None) != (self.height is None):
            raise ValueError("width and height are both fixed or both dynamic")
        if any(s <= 0 for s in self.std):
            raise ValueError("std must be positive")
        return self


class DepthSpec(_Frozen):
    output: DepthOutput
    min_depth_m: float = Field(0.1, gt=0.0)
    max_depth_m: float = Field(100.0, gt=0.0)
    multiplier: float = Field(1.0, gt=0.0, description="e.g. 5.4 for monodepth2's stereo-trained models (0.1 baseline)")
    focal_ratio: float | None = Field(
        None, gt=0.0, description="camera-aware depth: the focal length (fx / image width) its metres refer to; "
        "depth is rescaled by the session camera's fx/width over this (a wider lens sees things smaller, so "
        "nearer than they look); unset: used as it is"
    )
    canonical_fx_px: float | None = Field(
        None, gt=0.0, description="camera-aware depth by the input: the image is resized so that its focal length "
        "is this many pixels (the one camera the network learnt from), and its depth is metres as it is; "
        "unset: the image goes in at the working size"
    )
    camera_height_m: tuple[float, float] | None = Field(
        None, description="heights above the ground of the cameras it learnt from: the evidence for its metres "
        "(dfvo_core.metric_check); unset: its metres are never confirmed"
    )

    @model_validator(mode="after")
    def _check(self) -> DepthSpec:
        if self.min_depth_m >= self.max_depth_m:
            raise ValueError("min_depth_m must be below max_depth_m")
        if self.camera_height_m is not None and not 0 < self.camera_height_m[0] <= self.camera_height_m[1]:
            raise ValueError("camera_height_m is a range (low, high) of positive heights")
        if self.canonical_fx_px is not None and self.focal_ratio is not None:
            raise ValueError("canonical_fx_px (resize the input) and focal_ratio (rescale the output) "
                             "exclude each other")
        return self


class FlowSpec(_Frozen):
    """Flow output: ``output_stride`` is input size / output size; multiplying by ``output_scale`` gives
    pixels at the output resolution (LiteFlowNet level 1: stride 2, already in level-1 pixels)."""

    output_stride: int = Field(2, ge=1)
    output_scale: float = Field(1.0, gt=0.0)
    decoder_file: str | None = Field(None, description="flow_features only: the decoder graph beside it")
    num_feature_tensors: int | None = Field(None, ge=1, description="tensors passed from features to decoder")
    first_inputs: tuple[int, ...] | None = Field(
        None, description="flow_decoder: the first image's feature tensors it takes, in input order (all if unset)"
    )
    second_inputs: tuple[int, ...] | None = Field(
        None, description="flow_decoder: which feature tensors of the second image follow (all if unset)"
    )

    def decoder_inputs(self) -> tuple[tuple[int, ...], tuple[int, ...]]:
        everything = tuple(range(self.num_feature_tensors or 0))
        return self.first_inputs or everything, self.second_inputs or everything

    @model_validator(mode="after")
    def _check_inputs(self) -> FlowSpec:
        n = self.num_feature_tensors
        for name in ("first_inputs", "second_inputs"):
            picked = getattr(self, name)
            if picked is not None and (n is None or not picked or any(not 0 <= i < n for i in picked)):
                raise ValueError(f"{name} must name feature tensors 0…num_feature_tensors−1")
        return self


class ModelContract(_Frozen):
    contract_version: int = CONTRACT_VERSION
    kind: ModelKind
    name: str = Field(min_length=1)
    input: InputSpec = InputSpec()
    depth: DepthSpec | None = None
    flow: FlowSpec | None = None
    precision: str = Field("fp32", pattern="^(fp32|int8)$", description="int8: quantised (models.quantize)")
    licence: str = Field(min_length=1, description="licence of the weights")
    provenance: dict[str, str] = Field(default_factory=dict, description="source checkpoint, sha256, converter")

    @model_validator(mode="after")
    def _check(self) -> ModelContract:
        if self.contract_version != CONTRACT_VERSION:
            raise ValueError(f"contract_version {self.contract_version} is not {CONTRACT_VERSION}")
        is_depth = self.kind is ModelKind.DEPTH
        if is_depth and self.depth is None:
            raise ValueError("a depth model needs the 'depth' section")
        if not is_depth and self.flow is None:
            raise ValueError(f"a {self.kind} model needs the 'flow' section")
        if self.kind is ModelKind.FLOW_FEATURES and (self.flow is None or not self.flow.decoder_file):
            raise ValueError("a flow_features model must name its decoder in flow.decoder_file")
        if self.depth is not None and self.depth.canonical_fx_px is not None and self.input.width is not None:
            raise ValueError("depth.canonical_fx_px resizes the input: the model must take any input size")
        return self

    def to_json(self) -> str:
        return self.model_dump_json()

    @classmethod
    def from_json(cls, text: str, source: str = "model") -> ModelContract:
        try:
            data: Any = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ContractError(f"{source}: contract is not JSON: {exc}") from exc
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in first["loc"]) or "contract"
            raise ContractError(f"{source}: contract field '{where}' is wrong: {first['msg']}") from exc

    @classmethod
    def from_metadata(cls, metadata: dict[str, str], path: Path) -> ModelContract:
        """From ONNX metadata, or the sidecar ``<file>.json`` when the metadata holds none."""
        text = metadata.get(METADATA_KEY)
        sidecar = path.with_name(path.name + ".json")
        if text is None and sidecar.is_file():
            text = sidecar.read_text()
        if text is None:
            raise ContractError(f"{path.name}: no '{METADATA_KEY}' metadata and no sidecar {sidecar.name}")
        return cls.from_json(text, path.name)
