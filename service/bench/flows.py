"""``dfvo bench flows``: the classical dense flows OpenCV ships, for VO, measured against their time.

Candidates: DIS at each preset (ultrafast, fast, medium: the default set's, fine: medium refined to full
resolution) and Farnebäck (OpenCV's other dense flow in the main module). Per candidate, in one run:

* the time of a forward + backward pair at the working size (640×192, median over KITTI 06 frames);
* flow accuracy: EPE on the shared KITTI flow pair (all pixels with ground truth, and at the points the
  tracker selects) and on Middlebury RubberWhale;
* VO accuracy with everything else as the default set runs it: ATE 6-DoF on KITTI 06 and 07 (the default
  set's depth network, monocular), TUM fr1 xyz and rpy (their depth images).
"""

from __future__ import annotations

import itertools
import statistics
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from dfvo_core import DfvoConfig, FlowPair
from dfvo_core.evaluation import Alignment
from dfvo_core.frames import to_gray
from dfvo_core.sources.base import FlowSource
from dfvo_core.sources.dis_flow import DisFlow
from models.measure import InThreadMeasurer
from models.recipe import DepthKind, FlowKind
from models.registry import resolve_model_set
from service.bench.models import _flow_checks
from service.io.datasets import open_sequence
from service.io.training_data import WORK_SIZE
from service.runner import build_odometry, evaluate_against, measured_results, recipe_for

__all__ = ["FarnebackFlow", "bench_flows", "candidates"]

SEQUENCES = (
    ("kitti/06_f0000-0050", DepthKind.MODEL),
    ("kitti/07_f0000-0159", DepthKind.MODEL),
    ("tum/fr1_xyz_f000-099", DepthKind.IMAGE),
    ("tum/fr1_rpy_f000-149", DepthKind.IMAGE),
)


class FarnebackFlow:
    """OpenCV's Farnebäck flow (polynomial expansion), forward and backward, at OpenCV's documented
    example settings (pyramid 0.5, 3 levels, window 15, 3 iterations, poly_n 5, sigma 1.2)."""

    name = "farneback"

    def _flow(self, a: NDArray[np.uint8], b: NDArray[np.uint8]) -> NDArray[np.float32]:
        return np.asarray(cv2.calcOpticalFlowFarneback(a, b, None, 0.5, 3, 15, 3, 5, 1.2, 0), np.float32)

    def flow_pair(self, image_ref: NDArray[np.uint8], image_cur: NDArray[np.uint8]) -> FlowPair:
        ref, cur = to_gray(image_ref), to_gray(image_cur)
        return FlowPair(self._flow(ref, cur), self._flow(cur, ref))


def candidates() -> dict[str, FlowSource]:
    out: dict[str, FlowSource] = {f"dis-{p}": DisFlow(p) for p in ("ultrafast", "fast", "medium", "fine")}
    out["farneback"] = FarnebackFlow()
    return out


def _pair_ms(source: FlowSource, images: list[NDArray[np.uint8]], repeats: int) -> float:
    times = []
    for k in range(repeats):
        a, b = images[k % (len(images) - 1)], images[k % (len(images) - 1) + 1]
        start = time.perf_counter()
        source.flow_pair(a, b)
        times.append(1e3 * (time.perf_counter() - start))
    return float(statistics.median(times))


def _vo_ate(data: Path, name: str, depth: DepthKind, flow: FlowSource, frames: int | None) -> dict[str, Any]:
    seq = open_sequence(data / name)
    recipe = recipe_for(seq, depth, FlowKind.MODEL, resolve_model_set("default"))
    # the front end alone: what the flows are compared on (depth images would otherwise keep a local map)
    vo = build_odometry(seq, recipe, DfvoConfig().merged({"map": {"enabled": False}}), flow=flow)
    stream = itertools.islice(seq.frames(depth=depth is DepthKind.IMAGE), frames)
    results = list(measured_results(vo, stream, InThreadMeasurer(vo.depth_source, vo.flow_source)))
    assert seq.ground_truth is not None
    six = evaluate_against(seq.ground_truth, results, Alignment.SIX_DOF)
    return {"ate_6dof_m": six.ate, "rpe_deg": six.rpe_deg, "lost": sum(str(r.state) == "lost" for r in results)}


def bench_flows(data: Path, repeats: int = 30, sequences: tuple[tuple[str, DepthKind], ...] = SEQUENCES,
                only: list[str] | None = None, frames: int | None = None) -> dict[str, Any]:  # fmt: skip
    """``only``: those candidates; ``frames``: the first N frames of each sequence (default: all)."""
    seq = open_sequence(data / "kitti/06_f0000-0050")
    images = [np.asarray(cv2.resize(to_gray(seq.frame(s).image), WORK_SIZE, interpolation=cv2.INTER_AREA), np.uint8)
              for s in seq.specs[:8]]  # fmt: skip
    sources = {k: v for k, v in candidates().items() if not only or k in only}
    if not sources:
        raise ValueError(f"no flow candidate among {only}; choose from {sorted(candidates())}")
    checks = _flow_checks(sources, data)
    rows = []
    for name, source in sources.items():
        row: dict[str, Any] = {"flow": name, "pair_ms_640x192": _pair_ms(source, images, repeats), **checks[name]}
        for seq_name, depth in sequences:
            if (data / seq_name).exists():
                row[seq_name] = _vo_ate(data, seq_name, depth, source, frames)
        rows.append(row)
    base = next((r for r in rows if r["flow"] == "dis-medium"), rows[0])
    for r in rows:
        r["time_vs_dis_medium"] = r["pair_ms_640x192"] / base["pair_ms_640x192"]
    return {"rows": rows, "sequences": [s for s, _ in sequences], "repeats": repeats}
