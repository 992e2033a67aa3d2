"""``dfvo bench suite``: every real sequence of ``../shared/data`` with each depth kind it supports, in the
tracking modes auto (``hybrid``: essential matrix, PnP when it is unstable), ``essential`` and ``pnp``:
ATE 6-DoF and 7-DoF (m and % of the path), RPE, how often each method gave the pose, ms per frame. The
regression harness for tracker changes: a change is judged on all of it, not on KITTI alone.
"""

from __future__ import annotations

import statistics
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dfvo_core import DfvoConfig, TrackingMethod
from dfvo_core.config import TrackingMode
from dfvo_core.evaluation import Alignment
from models.recipe import DepthKind, FlowKind
from models.registry import resolve_model_set
from service.io.datasets import Sequence, open_sequence
from service.io.trajectory import read_trajectory
from service.runner import build_odometry, evaluate_against, recipe_for, run_sequence

__all__ = ["SUITE", "SuiteSequence", "bench_suite"]


@dataclass(frozen=True)
class SuiteSequence:
    name: str  # the folder under the data root
    kind: str  # what motion it holds
    opener: Callable[[Path], Sequence] = open_sequence


def _vamr(root: Path) -> Sequence:
    """The VAMR handheld checkerboard set: an image folder, its OpenCV-equivalent calibration and
    camera-to-world poses (KITTI rows) beside it."""
    values = dict(
        line.split()[:2] for line in (root / "camera_opencv_equivalent.txt").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    )  # fmt: skip
    keys = ("fx", "fy", "cx", "cy", "k1_opencv", "k2_opencv", "p1", "p2", "k3")
    seq = open_sequence(root / "images", [float(values[k]) for k in keys])
    seq.ground_truth = {int(e.key): e.T_w_c for e in read_trajectory(root / "poses.txt")}
    return seq


SUITE = (
    SuiteSequence("kitti/06_f0000-0050", "driving"),
    SuiteSequence("kitti/07_f0000-0159", "driving, turns and a stop"),
    SuiteSequence("kitti/raw_2011_09_26_drive_0001_sync", "driving (raw drive)"),
    SuiteSequence("tum/fr1_xyz_f000-099", "handheld RGB-D, translation"),
    SuiteSequence("tum/fr1_rpy_f000-149", "handheld RGB-D, rotation-dominant"),
    SuiteSequence("euroc/v1_01_easy_static_f00-29", "drone standing still"),
    SuiteSequence("vamr_checkerboard_f0001-0150", "handheld, close range, one dominant plane", _vamr),
)
MODES = (TrackingMode.HYBRID, TrackingMode.ESSENTIAL, TrackingMode.PNP)


def _depth_kinds(seq: Sequence) -> Iterator[DepthKind]:
    yield DepthKind.MODEL
    if seq.has_right and seq.baseline_m:
        yield DepthKind.STEREO
    if seq.has_depth:
        yield DepthKind.IMAGE
    yield DepthKind.NONE


def _row(seq: Sequence, name: str, depth: DepthKind, mode: TrackingMode, out: Path) -> dict[str, Any]:
    recipe = recipe_for(seq, depth, FlowKind.MODEL, resolve_model_set("default"))
    vo = build_odometry(seq, recipe, DfvoConfig().merged({"tracking": {"mode": str(mode)}}))
    results = run_sequence(seq, vo, recipe.depth, out / f"{name.replace('/', '_')}-{depth}-{mode}.txt").results
    assert seq.ground_truth is not None
    six, seven = (evaluate_against(seq.ground_truth, results, a) for a in (Alignment.SIX_DOF, Alignment.SEVEN_DOF))
    methods = {str(m): sum(r.method is m for r in results) for m in TrackingMethod}
    path = six.path_length_m

    def pct(ate: float) -> float | None:
        return 100 * ate / path if path > 0.01 else None  # a still camera has no path to divide by

    return {
        "sequence": name, "depth": str(depth), "mode": "auto" if mode is TrackingMode.HYBRID else str(mode),
        "frames": len(results), "path_m": path,
        "ate_6dof_m": six.ate, "ate_6dof_pct": pct(six.ate),
        "ate_7dof_m": seven.ate, "ate_7dof_pct": pct(seven.ate), "scale_7dof": seven.scale,
        "rpe_m": six.rpe_m, "rpe_deg": six.rpe_deg, "methods": {k: v for k, v in methods.items() if v},
        "lost": sum(str(r.state) == "lost" for r in results),
        "ms_per_frame_p50": statistics.median(sum(r.timings_ms.values()) for r in results[1:]),
    }  # fmt: skip


def bench_suite(data: Path, only: list[str] | None = None, on_row: Callable[[dict[str, Any]], None] | None = None
                ) -> dict[str, Any]:  # fmt: skip
    """Every suite sequence under ``data`` (``only``: names containing one of these); sequences that are
    absent are listed as skipped. Per (sequence, depth): whether auto is within 5 % of the better fixed
    mode (:func:`_auto_vs_fixed`)."""
    rows, skipped = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for item in SUITE:
            if only and not any(o in item.name for o in only):
                continue
            if not (data / item.name).exists():
                skipped.append(item.name)
                continue
            seq = item.opener(data / item.name)
            if not seq.ground_truth:
                skipped.append(f"{item.name} (no ground truth)")
                continue
            for depth in _depth_kinds(seq):
                for mode in MODES:
                    row = {"motion": item.kind, **_row(seq, item.name, depth, mode, Path(tmp))}
                    rows.append(row)
                    if on_row is not None:
                        on_row(row)
    return {"rows": rows, "skipped": skipped, "auto_vs_fixed": _auto_vs_fixed(rows)}


def _auto_vs_fixed(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (sequence, depth): auto against the better fixed mode, on ATE 6-DoF where the depth gives
    metres and on ATE 7-DoF without depth (a monocular trajectory's unit is arbitrary)."""
    checks = []
    for key in sorted({(r["sequence"], r["depth"]) for r in rows}):
        metric = "ate_7dof_m" if key[1] == DepthKind.NONE else "ate_6dof_m"
        by_mode = {r["mode"]: r[metric] for r in rows if (r["sequence"], r["depth"]) == key}
        best_fixed = min(by_mode.get("essential", np.inf), by_mode.get("pnp", np.inf))
        auto = by_mode.get("auto", np.inf)
        checks.append({"sequence": key[0], "depth": key[1], "metric": metric, "auto_m": auto,
                       "best_fixed_m": best_fixed, "auto_within_5pct": bool(auto <= 1.05 * best_fixed)})  # fmt: skip
    return checks
