"""The offline runner: build a pipeline for a sequence, track it, write poses as it goes, evaluate."""

from __future__ import annotations

import json
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from dfvo_core import DfvoConfig, Frame, FrameResult, OdometryState, VisualOdometry
from dfvo_core.evaluation import Alignment, OdometryMetrics, evaluate_odometry
from dfvo_core.local_map import refined_trajectory
from dfvo_core.sources.base import FlowSource
from models.measure import AheadMeasurer, InThreadMeasurer, Lookahead
from models.recipe import DepthKind, FlowKind, NetworkCache, SourceRecipe, build_sources, config_for
from models.registry import ModelSet
from service.io.datasets import DatasetError, Sequence
from service.io.datasets.tum import associate
from service.io.trajectory import PoseEntry, TrajectoryFormat, format_pose_line, read_trajectory

if TYPE_CHECKING:
    from models.measure import Measurer
    from models.pool import InferencePool

__all__ = [
    "AUTO",
    "RunSummary",
    "build_odometry",
    "evaluate_against",
    "measured_results",
    "recipe_for",
    "refined_results",
    "resolve_depth",
    "result_to_json",
    "run_sequence",
    "translation_norms_from_gt",
]

F64 = NDArray[np.float64]


AUTO = "auto"  # the CLI's --depth auto: stereo when a right image exists, depth images when there are, else none


def resolve_depth(seq: Sequence, kind: DepthKind | str) -> DepthKind:
    """The depth kind for a sequence: ``auto`` picks what it has; stereo and depth images must be there."""
    if kind == AUTO:
        if seq.has_right and seq.baseline_m:
            return DepthKind.STEREO
        return DepthKind.IMAGE if seq.has_depth else DepthKind.NONE
    kind = DepthKind(kind)
    if kind is DepthKind.STEREO and not (seq.has_right and seq.baseline_m):
        raise DatasetError(f"{seq.name}: --depth stereo needs right images and a baseline in the calibration")
    if kind is DepthKind.IMAGE and not seq.has_depth:
        raise DatasetError(f"{seq.name}: --depth image needs depth images (e.g. TUM depth.txt)")
    return kind


def recipe_for(
    seq: Sequence,
    depth: DepthKind | str,
    flow: FlowKind,
    model_set: ModelSet,
    depth_model: Path | None = None,
    flow_model: Path | None = None,
    precision: str = "exact",
) -> SourceRecipe:
    """The sources for a run on ``seq``: explicit network files win, then the kinds (``auto`` resolved
    against what the sequence has), then the model set."""
    kind = DepthKind.MODEL if depth_model is not None or depth == DepthKind.MODEL else resolve_depth(seq, depth)
    return SourceRecipe.resolve(kind, flow, model_set, depth_model=depth_model, flow_model=flow_model,
                                stereo_baseline_m=seq.baseline_m, precision=precision)  # fmt: skip


def build_odometry(seq: Sequence, recipe: SourceRecipe, config: DfvoConfig,
                   flow: FlowSource | None = None, threads: int | None = None) -> VisualOdometry:  # fmt: skip
    """The recipe's pipeline for ``seq``; ``flow``: another flow source in place of the recipe's (what
    ``dfvo bench flows`` compares); ``threads``: the networks' intra-op threads (None: every core)."""
    depth_source, flow_source = build_sources(recipe, NetworkCache(recipe.precision, threads))
    return VisualOdometry(seq.camera, flow or flow_source, depth_source, config_for(recipe, config))


def measured_results(vo: VisualOdometry, frames: Iterator[Frame], measurer: Measurer, stream: str = "run",
                     lookahead: int = 2) -> Iterator[FrameResult]:  # fmt: skip
    """Track with depth and flow from ``measurer``, submitted ``lookahead`` frames ahead of the geometry
    (with an inference pool, inference of frame k+1 overlaps the tracking of frame k; in-thread, the
    same calls in the same order)."""
    ahead = Lookahead(measurer, keep=lookahead + 1)
    queue: deque[tuple[Frame, float]] = deque()

    def submit_next() -> None:
        frame = next(frames, None)
        if frame is None:
            return
        start = time.perf_counter()
        prepared = vo.preparer.prepare(frame)
        queue.append((frame, (time.perf_counter() - start) * 1e3))
        ahead.submit(stream, prepared)

    for _ in range(lookahead):
        submit_next()
    state = OdometryState()
    while queue:
        frame, prep_ms = queue.popleft()
        submit_next()
        taken = ahead.take(stream, frame.index, state.tracker.frame_index)
        assert taken is not None, "a sequence's frames are measured in order"
        prepared, future = taken
        measured = future.result(timeout=600)
        timings = {"prepare": prep_ms, **measured.timings_ms}
        state, result = vo.track(state, vo.measurement(prepared, measured.depth_hw, measured.flow, timings),
                                 frame.translation_norm_m)  # fmt: skip
        yield result


def read_ahead(items: Iterator[Frame], depth: int) -> Iterator[Frame]:
    """``items`` produced on a thread of their own, at most ``depth`` ahead of the consumer; an error
    there is raised here, in order."""
    out: queue.Queue[tuple[Frame | None, BaseException | None]] = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def produce() -> None:
        try:
            for item in items:
                while not stop.is_set():
                    try:
                        out.put((item, None), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            out.put((None, None))
        except BaseException as exc:  # handed to the consumer
            out.put((None, exc))

    thread = threading.Thread(target=produce, name="dfvo-read", daemon=True)
    thread.start()
    try:
        while True:
            item, error = out.get()
            if error is not None:
                raise error
            if item is None:
                return
            yield item
    finally:
        stop.set()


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
        "metric_verdict": None if r.metric_verdict is None else str(r.metric_verdict),
        **r.diagnostics(),
        "keyframe": r.keyframe,
        "map_points": r.map_points,
        "map_bytes": r.map_bytes,
        "T_w_cur": r.T_w_cur[:3].round(9).tolist(),
        "timings_ms": {k: round(v, 3) for k, v in r.timings_ms.items()},
    }


@dataclass(frozen=True)
class RunSummary:
    results: list[FrameResult]
    trajectory_path: Path
    diagnostics_path: Path
    depth: DepthKind
    refined_path: Path | None = None  # with the local map: every pose after the later adjustments


def refined_results(results: list[FrameResult]) -> list[FrameResult]:
    """The results with each pose as the local map's later adjustments left it (the same list without
    a map)."""
    poses = refined_trajectory([(r.frame_index, r.T_w_cur, r.keyframe, r.revisions) for r in results])
    return [replace(r, T_w_cur=poses[r.frame_index]) for r in results]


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
    frames: Iterator[Frame] = seq.frames(right=depth is DepthKind.STEREO, depth=depth is DepthKind.IMAGE)
    if gt_norms is not None:
        frames = (replace(f, translation_norm_m=gt_norms.get(f.index)) for f in frames)
    frames = read_ahead(frames, 2)  # decoding the next images overlaps the tracking too
    results: list[FrameResult] = []
    with out.open("w") as traj, diag.open("w") as dj:
        # in one process, depth and flow of the next frames run on threads of their own (AheadMeasurer)
        measurer = pool or AheadMeasurer(InThreadMeasurer(vo.depth_source, vo.flow_source))
        try:
            for result in measured_results(vo, frames, measurer):
                traj.write(_pose_line(result, fmt))
                traj.flush()
                dj.write(json.dumps(result_to_json(result)) + "\n")
                results.append(result)
                if on_frame is not None:
                    on_frame(result)
        finally:
            if pool is None:
                measurer.close()
    refined_path = None
    if any(r.keyframe for r in results):  # the local map ran: its adjusted trajectory beside the online one
        refined_path = out.with_name(out.stem + ".refined" + out.suffix)
        with refined_path.open("w") as f:
            f.writelines(_pose_line(r, fmt) for r in refined_results(results))
    return RunSummary(results, out, diag, depth, refined_path)


def _pose_line(r: FrameResult, fmt: TrajectoryFormat) -> str:
    """A result's trajectory line (TUM: its timestamp, or its index when it has none)."""
    stamp = r.timestamp if r.timestamp is not None else float(r.frame_index)
    return format_pose_line(r.T_w_cur, fmt, stamp, r.frame_index) + "\n"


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
