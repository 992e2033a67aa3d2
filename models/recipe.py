"""Which sources measure a frame's depth and flow: one vocabulary, one typed recipe, one builder.

The CLI (``--depth``/``--flow``), the service's session options, the offline runner and the inference
workers all speak :class:`DepthKind` and :class:`FlowKind`; a :class:`SourceRecipe` is what they resolve
to (network files by path, never by guess), and :func:`build_sources` is the only place sources are made
from it, in-process or in a worker (a recipe is picklable).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING

from dfvo_core import DfvoConfig
from dfvo_core.errors import ConfigError
from dfvo_core.sources import DisFlow, SensorDepth, StereoDepth
from models.registry import ModelSet

if TYPE_CHECKING:
    from dfvo_core.sources.base import DepthSource, FlowSource
    from models.sources import OnnxDepth, OnnxFlow

__all__ = [
    "DIS_PRESETS",
    "DepthKind",
    "FlowKind",
    "NetworkCache",
    "SourceRecipe",
    "build_sources",
    "config_for",
    "map_for",
]


class DepthKind(StrEnum):
    MODEL = "model"  # a depth network: the model set's, or an ONNX file meeting the contract
    STEREO = "stereo"  # SGBM on the rectified right image and the stereo baseline
    IMAGE = "image"  # depth images: a depth camera's, sent with each frame or beside a sequence (TUM)
    NONE = "none"  # monocular without depth: relative scale only


class FlowKind(StrEnum):
    MODEL = "model"  # the model set's flow: its network, or DIS medium for a set without one
    DIS = "dis"  # OpenCV DIS, medium preset
    DIS_FINE = "dis-fine"  # medium refined down to full resolution
    DIS_FAST = "dis-fast"


DIS_PRESETS = {FlowKind.DIS: "medium", FlowKind.DIS_FINE: "fine", FlowKind.DIS_FAST: "fast"}


@dataclass(frozen=True)
class SourceRecipe:
    """A resolved recipe: ``depth`` is MODEL exactly when ``depth_model`` is set, ``flow`` is MODEL
    exactly when ``flow_model`` is (a set without a flow network resolves to DIS)."""

    depth: DepthKind
    flow: FlowKind
    depth_model: Path | None = None
    flow_model: Path | None = None
    stereo_baseline_m: float | None = None
    precision: str = "exact"  # of the networks: exact | fast | auto (models.runtime.Precision)

    def __post_init__(self) -> None:
        if (self.depth is DepthKind.MODEL) != (self.depth_model is not None):
            raise ConfigError("depth 'model' needs a depth network file, and only it")
        if (self.flow is FlowKind.MODEL) != (self.flow_model is not None):
            raise ConfigError("flow 'model' needs a flow network file, and only it")
        if self.depth is DepthKind.STEREO and not (self.stereo_baseline_m and self.stereo_baseline_m > 0):
            raise ConfigError("depth 'stereo' needs a positive stereo baseline")

    @classmethod
    def resolve(
        cls,
        depth: DepthKind,
        flow: FlowKind,
        model_set: ModelSet,
        *,
        depth_model: Path | None = None,
        flow_model: Path | None = None,
        stereo_baseline_m: float | None = None,
        precision: str = "exact",
    ) -> SourceRecipe:
        """Explicit network files win, then the kinds; ``model`` takes the model set's network (its flow:
        DIS medium when it has none)."""
        if depth_model is None and depth is DepthKind.MODEL:
            depth_model = model_set.depth
            if depth_model is None:
                raise ConfigError(f"model set '{model_set.name}' has no depth model; use depth none, stereo or image")
        if flow_model is None and flow is FlowKind.MODEL:
            flow_model = model_set.flow
        for path in (depth_model, flow_model):
            if path is not None and not path.is_file():
                raise ConfigError(f"model file {path} does not exist")
        return cls(
            DepthKind.MODEL if depth_model else depth,
            FlowKind.MODEL if flow_model else (FlowKind.DIS if flow is FlowKind.MODEL else flow),
            depth_model,
            flow_model,
            stereo_baseline_m if depth is DepthKind.STEREO else None,
            precision,
        )

    @property
    def depth_source_name(self) -> str:
        """What measures depth: the network file's name, ``stereo-sgbm``, ``depth-images`` or ``none``."""
        if self.depth_model is not None:
            return self.depth_model.name
        return {DepthKind.STEREO: "stereo-sgbm", DepthKind.IMAGE: "depth-images"}.get(self.depth, "none")

    @property
    def flow_source_name(self) -> str:
        """What measures flow: the network file's name or the DIS preset (``dis``, ``dis-fine``, …)."""
        return self.flow_model.name if self.flow_model is not None else str(self.flow)

    @property
    def networks(self) -> list[tuple[Path, str]]:
        """The network files it runs, with their kind (``depth``/``flow``)."""
        pairs = [(self.depth_model, "depth"), (self.flow_model, "flow")]
        return [(path, kind) for path, kind in pairs if path is not None]


class NetworkCache:
    """Loaded networks by (file, kind), shared by every pipeline of a process (ONNX Runtime and OpenVINO
    sessions are safe to run from several threads); loading checks the file's model contract."""

    def __init__(self, precision: str = "exact", threads: int | None = None, flow_cache_size: int = 2) -> None:
        self.precision, self.threads, self.flow_cache_size = precision, threads, flow_cache_size
        self._loaded: dict[tuple[str, str], OnnxDepth | OnnxFlow] = {}

    def load(self, path: Path, kind: str) -> OnnxDepth | OnnxFlow:
        """A new network from the file (ContractError names a wrong contract field)."""
        from models.runtime import Precision, RuntimeOptions
        from models.sources import OnnxDepth, OnnxFlow

        options = RuntimeOptions(Precision(self.precision), self.threads)
        if kind == "depth":
            return OnnxDepth(path, options)
        return OnnxFlow(path, options, cache_size=self.flow_cache_size)

    def get(self, path: Path, kind: str) -> OnnxDepth | OnnxFlow:
        key = (str(path), kind)
        if key not in self._loaded:
            self._loaded[key] = self.load(path, kind)
        return self._loaded[key]


def build_sources(recipe: SourceRecipe, networks: NetworkCache | None = None) -> tuple[DepthSource | None, FlowSource]:
    """The recipe's depth source (None: no depth) and flow source; networks come from ``networks``
    (a fresh cache at the recipe's precision when None)."""
    networks = networks or NetworkCache(recipe.precision)
    depth: DepthSource | None = None
    if recipe.depth_model is not None:
        depth = networks.get(recipe.depth_model, "depth")  # type: ignore[assignment]
    elif recipe.depth is DepthKind.STEREO:
        assert recipe.stereo_baseline_m is not None
        depth = StereoDepth(recipe.stereo_baseline_m)
    elif recipe.depth is DepthKind.IMAGE:
        depth = SensorDepth()
    if recipe.flow_model is not None:
        flow: FlowSource = networks.get(recipe.flow_model, "flow")  # type: ignore[assignment]
    else:
        flow = DisFlow(DIS_PRESETS[recipe.flow])
    return depth, flow


def _camera_heights(path: Path) -> tuple[float, float] | None:
    """The training cameras' heights a depth model's contract names (read once per file version: every
    session that uses the model asks)."""
    stat = path.stat()
    return _camera_heights_of(str(path), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=32)
def _camera_heights_of(path: str, mtime_ns: int, size: int) -> tuple[float, float] | None:
    from models.quantize import read_contract

    spec = read_contract(Path(path)).depth
    return spec.camera_height_m if spec is not None else None


def config_for(recipe: SourceRecipe, config: DfvoConfig) -> DfvoConfig:
    """The configuration for the recipe's depth: sensor depth (stereo, a depth camera) is used over the
    whole image (the reference's default crop of the top 30 % is meant for CNN depth, whose top rows are
    mostly sky) and is metric; a network's metres are judged against the camera heights its contract
    names (``dfvo_core.metric_check``); the local map's ``auto`` is decided (:func:`map_for`)."""
    depth = recipe.depth
    if depth in (DepthKind.IMAGE, DepthKind.STEREO) and config.depth.crop == DfvoConfig().depth.crop:
        config = config.merged({"depth": {"crop": [[0.0, 1.0], [0.0, 1.0]]}})
    if recipe.depth_model is not None:
        heights = config.metric.camera_height_m or _camera_heights(recipe.depth_model)
        config = config.merged({"metric": {"origin": "network", "camera_height_m": heights}})
    return map_for(recipe, config)


def map_for(recipe: SourceRecipe, config: DfvoConfig) -> DfvoConfig:
    """``[map] enabled = "auto"`` decided by the depth: on for a depth camera's images, where the
    windowed adjustment measured best (TUM fr1/rpy 0.096 → 0.032 m, fr1/xyz 0.0139 → 0.0134 m), off for
    stereo and a depth network, where it measured worse (KITTI 06 stereo 0.035 → 0.239 m), and without
    depth, where it has nothing to start its points from (README: The local map)."""
    if config.map.enabled != "auto":
        return config
    return config.merged({"map": {"enabled": recipe.depth is DepthKind.IMAGE}})
