"""The offline runner: build a pipeline for a sequence, track it, write poses as it goes, evaluate."""

from __future__ import annotations

import json
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from dataclasses import dataclass, replace
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from dfvo_core import DfvoConfig, Frame, FrameResult, OdometryState, PreparedFrame, VisualOdometry
from dfvo_core.evaluation import Alignment, OdometryMetrics, evaluate_odometry
from dfvo_core.sources import DisFlow, SensorDepth, StereoDepth
from dfvo_core.sources.base import DepthSource, FlowSource
from service.datasets import DatasetError, Sequence
from service.datasets.tum import associate
from service.trajectory_io import PoseEntry, TrajectoryFormat, format_pose_line, read_trajectory

if TYPE_CHECKING:
    from models.pool import InferencePool, InferenceResult, SourceSpec

__all__ = [
    "DepthKind",
    "FlowKind",
    "RunSummary",
    "build_odometry",
    "evaluate_against",
    "pool_spec",
    "pooled_results",
    "result_to_json",
    "run_sequence",
    "translation_norms_from_gt",
]

F64 = NDArray[np.float64]


class DepthKind(StrEnum):
    AUTO = "auto"  # stereo when a right image exists, files when depth images exist, else none
    STEREO = "stereo"
    FILES = "files"
    NONE = "none"
    MODEL = "model"  # an ONNX depth network (--depth-model)


class FlowKind(StrEnum):
    DIS = "dis"  # OpenCV's medium preset
    DIS_FINE = "dis-fine"  # refined down to full resolution
    DIS_FAST = "dis-fast"


# the one mapping from user-facing flow names (CLI, service sessions) to DisFlow presets
DIS_PRESETS = {FlowKind.DIS: "medium", FlowKind.DIS_FINE: "fine", FlowKind.DIS_FAST: "fast"}


def resolve_depth(seq: Sequence, kind: DepthKind) -> DepthKind:
    if kind is DepthKind.AUTO:
        if seq.has_right and seq.baseline_m:
            return DepthKind.STEREO
        return DepthKind.FILES if seq.has_depth else DepthKind.NONE
    if kind is DepthKind.STEREO and not (seq.has_right and seq.baseline_m):
        raise DatasetError(f"{seq.name}: --depth stereo needs right images and a baseline in the calibration")
    if kind is DepthKind.FILES and not seq.has_depth:
        raise DatasetError(f"{seq.name}: --depth files needs depth images (e.g. TUM depth.txt)")
    return kind


def config_for(depth: DepthKind, config: DfvoConfig) -> DfvoConfig:
    """Sensor depth (stereo, a depth camera) is used over the whole image; the reference's default crop
    of the top 30 % is meant for CNN depth, whose top rows are mostly sky."""
    if depth in (DepthKind.FILES, DepthKind.STEREO) and config.depth.crop == DfvoConfig().depth.crop:
        return config.merged({"depth": {"crop": [[0.0, 1.0], [0.0, 1.0]]}})
    return config


def build_odometry(
    seq: Sequence,
    depth: DepthKind,
    flow: FlowKind,
    config: DfvoConfig,
    depth_model: Path | None = None,
    flow_model: Path | None = None,
    precision: str = "exact",
) -> tuple[VisualOdometry, DepthKind]:
    """Sources for a run: ``depth_model`` / ``flow_model`` (ONNX files) override ``depth`` / ``flow``."""
    if depth_model is not None or flow_model is not None:
        from models.runtime import Precision, RuntimeOptions
        from models.sources import OnnxDepth, OnnxFlow

        options = RuntimeOptions(precision=Precision(precision))
        vo, kind = build_odometry(seq, DepthKind.NONE if depth_model else depth, flow, config)
        if depth_model is not None:
            vo.depth_source, kind = OnnxDepth(depth_model, options), DepthKind.MODEL
        if flow_model is not None:
            vo.flow_source = OnnxFlow(flow_model, options)
        return vo, kind
    depth = resolve_depth(seq, depth)
    depth_source: DepthSource | None = None
    if depth is DepthKind.STEREO:
        assert seq.baseline_m is not None
        depth_source = StereoDepth(seq.baseline_m)
    elif depth is DepthKind.FILES:
        depth_source = SensorDepth()
    preset = DIS_PRESETS[flow]
    flow_source: FlowSource = DisFlow(preset)
    vo = VisualOdometry(seq.camera, flow_source, depth_source, config_for(depth, config))
    return vo, depth


def pool_spec(seq: Sequence, depth: DepthKind, flow: FlowKind, depth_model: Path | None, flow_model: Path | None,
              precision: str) -> SourceSpec:  # fmt: skip
    """The same sources as ``build_odometry``, as a recipe for inference workers."""
    from models.pool import SourceSpec

    preset = DIS_PRESETS[flow]
    flow_spec: tuple[object, ...] = ("onnx", str(flow_model)) if flow_model else ("dis", preset)
    depth_spec: tuple[object, ...] | None = None
    if depth_model is not None:
        depth_spec = ("onnx", str(depth_model))
    elif depth is DepthKind.STEREO:
        depth_spec = ("stereo", seq.baseline_m)
    elif depth is DepthKind.FILES:
        depth_spec = ("files",)
    return SourceSpec(flow=flow_spec, depth=depth_spec, precision=precision)


def pooled_results(vo: VisualOdometry, frames: Iterator[Frame], pool: InferencePool, stream: str = "run",
                   lookahead: int = 2) -> Iterator[FrameResult]:  # fmt: skip
    """Track with depth and flow measured in the pool, ``lookahead`` frames ahead of the geometry
    (inference of frame k+1 overlaps the tracking of frame k)."""
    queue: deque[tuple[Frame, PreparedFrame, Future[InferenceResult], float]] = deque()
    ref: list[NDArray[np.uint8] | None] = [None]

    def submit_next() -> None:
        frame = next(frames, None)
        if frame is None:
            return
        start = time.perf_counter()
        prepared = vo.preparer.prepare(frame)
        prep_ms = (time.perf_counter() - start) * 1e3
        queue.append((frame, prepared, pool.submit(stream, prepared, ref[0]), prep_ms))
        ref[0] = prepared.image_work

    for _ in range(lookahead):
        submit_next()
    state = OdometryState()
    while queue:
        frame, prepared, future, prep_ms = queue.popleft()
        submit_next()
        measured = future.result(timeout=600)
        timings = {"prepare": prep_ms, **measured.timings_ms}
        state, result = vo.track(state, vo.measurement(prepared, measured.depth_hw, measured.flow, timings),
                                 frame.translation_norm_m)  # fmt: skip
        yield result


def translation_norms_from_gt(seq: Sequence, gt_file: Path) -> dict[int, float]:
    """Per frame index, ‖translation‖ between the previous frame's and this frame's ground truth."""
    entries = read_trajectory(gt_file)
    if entries[0].timestamp is not None and seq.specs and seq.specs[0].timestamp is not None:
        idx = associate([float(s.timestamp or 0.0) for s in seq.specs], [float(e.timestamp or 0.0) for e in entries])
        poses = {s.index: entries[j].T_w_c for s, j in zip(seq.specs, idx, strict=True) if j is not None}
    else:
        poses = {int(e.key): e.T_w_c for e in entries}
    norms = {}
    for spec_prev, spec in zip(seq.specs[:-1], seq.specs[1:], strict=True):
        a, b = poses.get(spec_prev.index), poses.get(spec.index)
        if a is not None and b is not None:
            norms[spec.index] = float(np.linalg.norm(b[:3, 3] - a[:3, 3]))
    return norms


def result_to_json(r: FrameResult) -> dict[str, Any]:
    return {
        "frame": r.frame_index,
        "timestamp": r.timestamp,
        "method": str(r.method),
        "state": str(r.state),
        "scale": r.scale,
        "scale_source": str(r.scale_source),
        "metric": r.metric,
        **r.diagnostics(),
        "T_w_cur": r.T_w_cur[:3].round(9).tolist(),
        "timings_ms": {k: round(v, 3) for k, v in r.timings_ms.items()},
    }


@dataclass(frozen=True)
class RunSummary:
    results: list[FrameResult]
    trajectory_path: Path
    diagnostics_path: Path
    depth: DepthKind


def run_sequence(
    seq: Sequence,
    vo: VisualOdometry,
    depth: DepthKind,
    out: Path,
    fmt: TrajectoryFormat = TrajectoryFormat.KITTI,
    gt_norms: dict[int, float] | None = None,
    on_frame: Callable[[FrameResult], None] | None = None,
    pool: InferencePool | None = None,
) -> RunSummary:
    """Track every frame; each pose line is flushed as soon as it is computed."""
    out.parent.mkdir(parents=True, exist_ok=True)
    diag = out.with_name(out.stem + ".frames.jsonl")
    frames: Iterator[Frame] = seq.frames(right=depth is DepthKind.STEREO, depth=depth is DepthKind.FILES)
    if gt_norms is not None:
        frames = (replace(f, translation_norm_m=gt_norms.get(f.index)) for f in frames)
    results: list[FrameResult] = []
    with out.open("w") as traj, diag.open("w") as dj:
        for result in vo.run(frames) if pool is None else pooled_results(vo, frames, pool):
            stamp = result.timestamp if result.timestamp is not None else float(result.frame_index)
            traj.write(format_pose_line(result.T_w_cur, fmt, stamp) + "\n")
            traj.flush()
            dj.write(json.dumps(result_to_json(result)) + "\n")
            results.append(result)
            if on_frame is not None:
                on_frame(result)
    return RunSummary(results, out, diag, depth)


def evaluate_against(
    gt: dict[int, F64], results_or_entries: list[FrameResult] | list[PoseEntry], alignment: Alignment
) -> OdometryMetrics:
    pred: dict[float, F64] = {}
    for item in results_or_entries:
        if isinstance(item, FrameResult):
            pred[float(item.frame_index)] = item.T_w_cur
        else:
            pred[item.key] = item.T_w_c
    pred = {k: v for k, v in pred.items() if int(k) in gt}
    return evaluate_odometry({float(k): v for k, v in gt.items()}, pred, alignment)
