"""``dfvo bench scale``: a depth network's metres frame to frame, alone and through the scale filter.

One sequence with ground truth, tracked twice with the same depth network and flow: the network's scale
alone (``[scale] relative_sigma = 0``, the reference) and filtered (the configuration's, by default on).
Per run: the ATE (6-DoF: metres; 7-DoF: the shape) and, frame by frame against the true translation
length ``g_k``:

* the network's scale error ``log(s_net,k / g_k)``: its mean, spread and lag-1 autocorrelation (errors
  that persist over frames are what a filter cannot average away);
* the relative scale's step error ``log(s_rel,k / s_k−1) − log(g_k / g_k−1)``: how well the last frame's
  triangulated depth carries the scale to this frame (its mean is a drift per frame);
* the filtered scale's error ``log(s_k / g_k)``;
* the time of the triangulation the filter needs (the tracker's ``scale_depth`` stage, median).
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from dfvo_core import DfvoConfig, FrameResult
from dfvo_core.evaluation import Alignment
from models.recipe import DepthKind, FlowKind
from models.registry import resolve_model_set
from service.io.datasets import open_sequence
from service.runner import build_odometry, evaluate_against, recipe_for, run_sequence

__all__ = ["bench_scale"]

MIN_STEP_M = 0.005  # frames moving less are left out of the per-frame statistics (a ratio of the ground truth's noise)


def bench_scale(source: Path, config: DfvoConfig | None = None, model_set: str = "default") -> dict[str, Any]:
    seq = open_sequence(source)
    if not seq.ground_truth:
        raise ValueError(f"{source}: no ground truth to measure the scale against")
    recipe = recipe_for(seq, DepthKind.MODEL, FlowKind.MODEL, resolve_model_set(model_set))
    base = config or DfvoConfig()
    runs = {}
    for name, cfg in (("network", base.merged({"scale": {"relative_sigma": 0.0}})), ("filtered", base)):
        vo = build_odometry(seq, recipe, cfg)
        with tempfile.TemporaryDirectory() as tmp:
            results = run_sequence(seq, vo, recipe.depth, Path(tmp) / f"{name}.txt").results
        runs[name] = _report(results, seq.ground_truth)
    return {"sequence": seq.name, "frames": len(seq), "model_set": model_set,
            "relative_sigma": base.scale.relative_sigma, "network_sigma": base.scale.network_sigma, **runs}  # fmt: skip


def _report(results: list[FrameResult], gt: dict[int, Any]) -> dict[str, Any]:
    ate = {a: evaluate_against(gt, results, Alignment(a)).ate for a in ("6dof", "7dof")}
    by_index = {r.frame_index: r for r in results}
    true_len = {k: float(np.linalg.norm((np.linalg.inv(gt[k - 1]) @ gt[k])[:3, 3]))
                for k in by_index if k - 1 in gt and k in gt}  # fmt: skip
    network, filtered, steps = [], [], []
    for k, r in by_index.items():
        g = true_len.get(k)
        if g is None or g < MIN_STEP_M or r.scale is None:
            continue
        filtered.append(np.log(r.scale / g))
        if r.scale_network is not None:
            network.append(np.log(r.scale_network / g))
        before, g_before = by_index.get(k - 1), true_len.get(k - 1)
        if r.scale_relative is not None and before is not None and before.scale and g_before and g_before >= MIN_STEP_M:
            steps.append(np.log(r.scale_relative / before.scale) - np.log(g / g_before))
    mono_ms = [r.timings_ms["scale_depth"] for r in results if "scale_depth" in r.timings_ms]
    return {
        "ate_6dof_m": ate["6dof"], "ate_7dof_m": ate["7dof"],
        "network_log_error": _stats(network, lag1=True),
        "relative_step_log_error": _stats(steps),
        "scale_log_error": _stats(filtered, lag1=True),
        "scale_depth_ms_p50": float(np.median(mono_ms)) if mono_ms else None,
    }  # fmt: skip


def _stats(values: list[float], lag1: bool = False) -> dict[str, Any]:
    v = np.asarray(values, dtype=np.float64)
    out: dict[str, Any] = {"n": int(v.size), "mean": float(v.mean()) if v.size else None,
                           "std": float(v.std()) if v.size else None}  # fmt: skip
    if lag1:
        c = v - v.mean() if v.size else v
        out["lag1_autocorrelation"] = float(np.dot(c[:-1], c[1:]) / np.dot(c, c)) if v.size > 2 else None
    return out
