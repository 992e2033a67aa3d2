"""``dfvo bench geometry``: per-frame time of the geometry stages, ours and reference-style, same run.

Input: a synthetic 640x192 street scene with exact depth and flow plus Gaussian flow noise, so both
configurations see identical frames. Timed: fb consistency + selection, E + GRIC (+ H), scale,
and whatever fallback fires, i.e. everything in ``Tracker.step``; depth and flow are not timed.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np

from dfvo_core import DfvoConfig, FlowPair, Intrinsics, Tracker, TrackerState
from dfvo_core.se3 import relative_se3, so3_angle_deg
from dfvo_core.synthetic import StreetScene, exact_flow_pair, street_trajectory
from dfvo_core.tracker import FrameObservation

__all__ = ["bench_geometry"]

BENCH_CAMERA = Intrinsics(370.0, 370.0, 319.5, 95.5, 640, 192)


def _pairs(noise_px: float, n_pairs: int = 6, seed: int = 0) -> list[tuple[FlowPair, np.ndarray, np.ndarray]]:
    scene = StreetScene(seed)
    poses = street_trajectory(n_pairs + 1, step_m=1.0, seed=seed)
    depths = [scene.render(BENCH_CAMERA, T)[1] for T in poses]
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n_pairs):
        T_ref_cur = relative_se3(poses[k], poses[k + 1])
        flow = exact_flow_pair(depths[k], depths[k + 1], BENCH_CAMERA.K, T_ref_cur)
        noisy = FlowPair(
            (flow.forward_hw2 + rng.normal(0.0, noise_px, flow.forward_hw2.shape)).astype(np.float32),
            flow.backward_hw2,
        )
        out.append((noisy, depths[k + 1], T_ref_cur))
    return out


def _time_config(
    config: DfvoConfig, pairs: list[tuple[FlowPair, np.ndarray, np.ndarray]], frames: int
) -> dict[str, Any]:
    tracker = Tracker(BENCH_CAMERA, config)
    totals, rot_errs = [], []
    stages: dict[str, list[float]] = {}
    base = tracker.step(TrackerState(), FrameObservation(0, depth_hw=pairs[0][1]))[0]
    for i in range(frames):
        flow, depth, T_true = pairs[i % len(pairs)]
        state = TrackerState(frame_index=0, depth_ref_hw=base.depth_ref_hw)
        start = time.perf_counter()
        _, result = tracker.step(state, FrameObservation(1, flow=flow, depth_hw=depth))
        totals.append((time.perf_counter() - start) * 1e3)
        for name, ms in result.timings_ms.items():
            stages.setdefault(name, []).append(ms)
        rot_errs.append(so3_angle_deg(relative_se3(T_true, result.T_ref_cur)))
    return {
        "median_ms": statistics.median(totals),
        "stages_ms": {k: round(statistics.median(v), 3) for k, v in stages.items()},
        "rot_err_deg": statistics.median(rot_errs),
    }


def bench_geometry(frames: int = 60, noise_px: float = 0.1) -> dict[str, Any]:
    pairs = _pairs(noise_px)
    ours_cfg, ref_cfg = DfvoConfig(), DfvoConfig.reference()
    _time_config(ours_cfg, pairs, 3)  # warm-up (OpenCV thread pools, caches)
    _time_config(ref_cfg, pairs, 3)
    # interleave halves so drift in machine load hits both alike
    half = max(1, frames // 2)
    a1, b1 = _time_config(ours_cfg, pairs, half), _time_config(ref_cfg, pairs, half)
    a2, b2 = _time_config(ours_cfg, pairs, frames - half), _time_config(ref_cfg, pairs, frames - half)
    ours = statistics.median([a1["median_ms"], a2["median_ms"]])
    ref = statistics.median([b1["median_ms"], b2["median_ms"]])
    return {
        "resolution": [640, 192],
        "num_points": ours_cfg.keypoints.num_points,
        "noise_px": noise_px,
        "frames": frames,
        "median_ms": ours,
        "reference_median_ms": ref,
        "speedup": ref / ours,
        "stages_ms": a1["stages_ms"],
        "reference_stages_ms": b1["stages_ms"],
        "rot_err_deg": a1["rot_err_deg"],
        "reference_rot_err_deg": b1["rot_err_deg"],
    }
