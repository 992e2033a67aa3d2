"""``dfvo bench suite``: every real sequence of ``../shared/data`` and the synthetic hand-held scenes, with
each depth kind they support, in the tracking modes auto (``hybrid``: E+scale and PnP chosen by evidence
per frame), ``essential`` and ``pnp``: ATE 6-DoF and 7-DoF (m and % of the path), RPE, how often each
method gave the pose, ms per frame. With DIS flow (the default set's) the ``pnp`` rows are the classical
baseline: DIS + PnP on the previous frame's depth, every frame. The regression harness for tracker
changes: a change is judged on all of it, not on KITTI alone.
"""

from __future__ import annotations

import statistics
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dfvo_core import DfvoConfig, FrameResult, TrackingMethod
from dfvo_core.config import TrackingMode
from dfvo_core.evaluation import Alignment, OdometryMetrics, aligned_positions
from models.recipe import DepthKind, FlowKind, config_for
from models.registry import resolve_model_set
from service.io.datasets import Sequence, open_sequence
from service.io.handheld import render_handheld_sequence
from service.io.trajectory import read_trajectory
from service.runner import build_odometry, evaluate_against, recipe_for, refined_results, run_sequence

__all__ = ["SUITE", "SuiteSequence", "bench_suite"]


@dataclass(frozen=True)
class SuiteSequence:
    name: str  # the folder under the data root, or ``synthetic/handheld-<motion>``
    kind: str  # what motion it holds
    opener: Callable[[Path], Sequence] = open_sequence

    @property
    def synthetic_motion(self) -> str | None:
        prefix = "synthetic/handheld-"
        return self.name[len(prefix) :] if self.name.startswith(prefix) else None

    def locate(self, data: Path, cache: Path) -> Path | None:
        """The sequence's folder: under ``data``, or rendered once into ``cache`` (synthetic)."""
        motion = self.synthetic_motion
        if motion is None:
            return data / self.name if (data / self.name).exists() else None
        return render_handheld_sequence(cache / self.name, motion, SYNTHETIC_FRAMES)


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
    SuiteSequence("synthetic/handheld-orbit", "synthetic room, object-centred hand-held arc"),
    SuiteSequence("synthetic/handheld-turn", "synthetic room, rotation-dominant hand-held turns"),
    SuiteSequence("synthetic/handheld-sweep", "synthetic room, hand-held sweep over a desk"),
    SuiteSequence("synthetic/handheld-fast-turn", "synthetic room, fast hand-held turns, motion blur"),
)
SYNTHETIC_FRAMES = 120
MODES = (TrackingMode.HYBRID, TrackingMode.ESSENTIAL, TrackingMode.PNP)


def _depth_kinds(seq: Sequence) -> Iterator[DepthKind]:
    yield DepthKind.MODEL
    if seq.has_right and seq.baseline_m:
        yield DepthKind.STEREO
    if seq.has_depth:
        yield DepthKind.IMAGE
    yield DepthKind.NONE


def _row(seq: Sequence, name: str, depth: DepthKind, mode: TrackingMode, out: Path, plot: Path | None,
         seeds: tuple[int, ...] = (DfvoConfig().seed,),
         config: DfvoConfig | None = None) -> dict[str, Any]:  # fmt: skip
    """One (sequence, depth, mode) row; with several ``seeds`` (the RANSAC samplers' seeds) the ATE and RPE
    figures are medians over the runs, and the per-seed ATEs are kept (methods and timing: first seed).
    ``config``: the configuration the mode and seed are set on (default: the defaults)."""
    recipe = recipe_for(seq, depth, FlowKind.MODEL, resolve_model_set("default"))
    windowed = config_for(recipe, config or DfvoConfig()).map.on  # as the run decides it
    label = f"{name.replace('/', '_')}-{depth}-{'auto' if mode is TrackingMode.HYBRID else mode}{'-map' * windowed}"
    assert seq.ground_truth is not None
    runs: list[tuple[list[FrameResult], OdometryMetrics, OdometryMetrics]] = []
    for seed in seeds:
        base = config or DfvoConfig()
        vo = build_odometry(seq, recipe, base.merged({"seed": seed, "tracking": {"mode": str(mode)}}))
        results = run_sequence(seq, vo, recipe.depth, out / f"{label}.txt").results
        gt = seq.ground_truth
        runs.append((results, evaluate_against(gt, results, Alignment.SIX_DOF),
                     evaluate_against(gt, results, Alignment.SEVEN_DOF)))  # fmt: skip
    results, six, seven = runs[0]
    refined = {}
    if windowed:  # the local map's figures: its adjusted trajectory, its keyframes, its cost a frame
        later = refined_results(results)
        refined = {"ate_6dof_refined_m": evaluate_against(seq.ground_truth, later, Alignment.SIX_DOF).ate,
                   "ate_7dof_refined_m": evaluate_against(seq.ground_truth, later, Alignment.SEVEN_DOF).ate,
                   "keyframes": sum(r.keyframe for r in results),
                   "map_ms_p50": statistics.median(r.timings_ms.get("map", 0.0) for r in results[1:]),
                   "map_bytes_p50": statistics.median(r.map_bytes for r in results),
                   "map_bytes_max": max(r.map_bytes for r in results)}  # fmt: skip
    methods = {str(m): sum(r.method is m for r in results) for m in TrackingMethod}
    path = six.path_length_m
    if plot is not None:
        _plot(plot / f"{label}.png", seq, results, depth, six.ate if depth is not DepthKind.NONE else seven.ate)

    def pct(ate: float) -> float | None:
        return 100 * ate / path if path > 0.01 else None  # a still camera has no path to divide by

    def median(values: list[float | None]) -> float | None:
        known = [v for v in values if v is not None]
        return float(statistics.median(known)) if known else None

    ate6, ate7 = float(statistics.median(r[1].ate for r in runs)), float(statistics.median(r[2].ate for r in runs))
    return {
        "sequence": name, "depth": str(depth), "mode": "auto" if mode is TrackingMode.HYBRID else str(mode),
        "map": windowed,
        "frames": len(results), "path_m": path,
        "ate_6dof_m": ate6, "ate_6dof_pct": pct(ate6), "ate_7dof_m": ate7, "ate_7dof_pct": pct(ate7),
        "scale_7dof": seven.scale, "rpe_m": median([r[1].rpe_m for r in runs]),
        "rpe_deg": median([r[1].rpe_deg for r in runs]), "methods": {k: v for k, v in methods.items() if v},
        "lost": sum(str(r.state) == "lost" for r in results),
        "ms_per_frame_p50": statistics.median(sum(r.timings_ms.values()) for r in results[1:]),
        "seeds": list(seeds), "ate_6dof_m_per_seed": [r[1].ate for r in runs],
        "ate_7dof_m_per_seed": [r[2].ate for r in runs],
        **_scale_honesty(results, seq.ground_truth), **refined,
    }  # fmt: skip


SCALE_WINDOW = 10  # frames over which a frame's scale error is measured (one frame's motion is noise)


def _scale_honesty(results: list[FrameResult], gt: dict[int, Any]) -> dict[str, Any]:
    """Whether the frames that say they are metric are: a frame's scale error is the length of the
    estimated path over the last ``SCALE_WINDOW`` frames against ground truth's; of the frames marked
    metric, the share whose error is over 25 % (should be 0), and of those not marked metric, the share
    within 10 % (metres it did not claim). Frames whose window moved under 1 cm are not counted."""
    by_index = {r.frame_index: r for r in results}
    metric_off = metric_n = other_ok = other_n = 0
    for r in results:
        window = [by_index.get(r.frame_index - k) for k in range(SCALE_WINDOW)]
        idx = [w.frame_index for w in window if w is not None]
        if len(idx) < SCALE_WINDOW or any(i not in gt or i - 1 not in gt for i in idx):
            continue
        true_len = sum(float(np.linalg.norm(gt[i][:3, 3] - gt[i - 1][:3, 3])) for i in idx)
        est_len = sum(float(np.linalg.norm(w.T_ref_cur[:3, 3])) for w in window if w is not None)
        if true_len < 0.01:
            continue
        err = abs(est_len / true_len - 1.0)
        if r.metric:
            metric_n += 1
            metric_off += err > 0.25
        else:
            other_n += 1
            other_ok += err <= 0.10
    verdicts = [str(r.metric_verdict) for r in results if r.metric_verdict is not None]
    return {
        "frames_metric": metric_n, "metric_scale_off_25pct_share": metric_off / metric_n if metric_n else None,
        "frames_not_metric": other_n, "not_metric_scale_within_10pct_share": other_ok / other_n if other_n else None,
        "final_metric_verdict": verdicts[-1] if verdicts else None,
    }  # fmt: skip


def _plot(path: Path, seq: Sequence, results: list[FrameResult], depth: DepthKind, ate: float) -> None:
    from service.io.plots import plot_trajectory

    assert seq.ground_truth is not None
    align = Alignment.SEVEN_DOF if depth is DepthKind.NONE else Alignment.SIX_DOF
    pred = {float(r.frame_index): r.T_w_cur for r in results if r.frame_index in seq.ground_truth}
    est, gt = aligned_positions({float(k): v for k, v in seq.ground_truth.items()}, pred, align)
    plot_trajectory(path, est, gt, f"{path.stem}", f"ATE ({align}) {ate:.4f} m")


def bench_suite(data: Path, only: list[str] | None = None, on_row: Callable[[dict[str, Any]], None] | None = None,
                cache: Path = Path("runs/cache"), plot: Path | None = None, seeds: int = 1,
                depths: list[str] | None = None, config: DfvoConfig | None = None,
                modes: tuple[TrackingMode, ...] = MODES, windowed: bool = False) -> dict[str, Any]:  # fmt: skip
    """Every suite sequence under ``data`` (``only``: names containing one of these); sequences that are
    absent are listed as skipped. Synthetic sequences are rendered once into ``cache``; ``plot``: a
    folder for one trajectory plot per row; ``seeds``: runs per row (medians reported, RANSAC seeds
    4869, 4870, …); ``depths``: only these depth kinds. Per (sequence, depth): whether auto is within 5 % of the
    better fixed mode (:func:`_auto_vs_fixed`); per synthetic sequence with its exact depth: whether
    auto's ATE 6-DoF is within 2 % of the path or 1 cm (:func:`_synthetic_bound`). ``config``: the
    configuration every row starts from (an A/B of a tracker change); ``modes``: only these modes;
    ``windowed``: each row also with the local map and its windowed adjustment (``map: true`` rows;
    only the front end's rows are checked against the bounds)."""
    rows, skipped = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for item in SUITE:
            if only and not any(o in item.name for o in only):
                continue
            root = item.locate(data, cache)
            if root is None:
                skipped.append(item.name)
                continue
            seq = item.opener(root)
            if not seq.ground_truth:
                skipped.append(f"{item.name} (no ground truth)")
                continue
            for depth in _depth_kinds(seq):
                if depths and str(depth) not in depths:
                    continue
                for mode in modes:
                    base = config or DfvoConfig()
                    seed_list = tuple(base.seed + k for k in range(seeds))
                    variants = [base.merged({"map": {"enabled": False}})]
                    if windowed and depth is not DepthKind.NONE:  # the map starts its points from depth
                        variants.append(base.merged({"map": {"enabled": True}}))
                    for variant in variants:
                        row = {"motion": item.kind,
                               **_row(seq, item.name, depth, mode, Path(tmp), plot, seed_list, variant)}  # fmt: skip
                        rows.append(row)
                        if on_row is not None:
                            on_row(row)
    front = [r for r in rows if not r.get("map")]
    return {"rows": rows, "skipped": skipped, "auto_vs_fixed": _auto_vs_fixed(front),
            "synthetic_bound": _synthetic_bound(front), "windowed": _windowed(rows)}  # fmt: skip


def _windowed(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (sequence, depth, mode) with a map row: the front end's ATE against the map's, online and
    adjusted (6-DoF with metric depth), the keyframes and the map's median ms a frame."""
    out = []
    for r in rows:
        if not r.get("map"):
            continue
        front = next((f for f in rows if not f.get("map") and (f["sequence"], f["depth"], f["mode"]) ==
                      (r["sequence"], r["depth"], r["mode"])), None)  # fmt: skip
        out.append({"sequence": r["sequence"], "depth": r["depth"], "mode": r["mode"],
                    "front_end_ate_6dof_m": None if front is None else front["ate_6dof_m"],
                    "front_end_ate_7dof_m": None if front is None else front["ate_7dof_m"],
                    "map_ate_6dof_m": r["ate_6dof_m"], "map_ate_7dof_m": r["ate_7dof_m"],
                    "refined_ate_6dof_m": r["ate_6dof_refined_m"], "refined_ate_7dof_m": r["ate_7dof_refined_m"],
                    "keyframes": r["keyframes"], "map_ms_p50": r["map_ms_p50"],
                    "map_bytes_p50": r["map_bytes_p50"], "map_bytes_max": r["map_bytes_max"],
                    "ms_per_frame_p50": r["ms_per_frame_p50"]})  # fmt: skip
    return out


def _auto_vs_fixed(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (sequence, depth): auto against the better fixed mode, on ATE 6-DoF where the depth gives
    metres and on ATE 7-DoF without depth (a monocular trajectory's unit is arbitrary)."""
    checks = []
    for key in sorted({(r["sequence"], r["depth"]) for r in rows}):
        metric = "ate_7dof_m" if key[1] == DepthKind.NONE else "ate_6dof_m"
        by_mode = {r["mode"]: r[metric] for r in rows if (r["sequence"], r["depth"]) == key}
        if "auto" not in by_mode or not {"essential", "pnp"} & by_mode.keys():
            continue  # a run of some modes only has nothing to compare
        best_fixed = min(by_mode.get("essential", np.inf), by_mode.get("pnp", np.inf))
        auto = by_mode.get("auto", np.inf)
        checks.append({"sequence": key[0], "depth": key[1], "metric": metric, "auto_m": auto,
                       "best_fixed_m": best_fixed, "auto_within_5pct": bool(auto <= 1.05 * best_fixed)})  # fmt: skip
    return checks


def _synthetic_bound(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Auto with the exact depth on each synthetic scene: ATE 6-DoF ≤ max(2 % of the path, 1 cm)."""
    out = []
    for r in rows:
        if r["sequence"].startswith("synthetic/") and r["depth"] == DepthKind.IMAGE and r["mode"] == "auto":
            bound = max(0.02 * r["path_m"], 0.01)
            out.append({"sequence": r["sequence"], "ate_6dof_m": r["ate_6dof_m"], "bound_m": bound,
                        "within": bool(r["ate_6dof_m"] <= bound)})  # fmt: skip
    return out


def markdown_table(report: dict[str, Any]) -> str:
    """The suite as one Markdown row per (sequence, depth): ATE of auto and of the fixed modes (6-DoF with
    metric depth, 7-DoF without), auto's RPE and ms per frame, and which models auto used."""
    lines = [
        "| motion | sequence | depth | ATE auto | essential | pnp (the DIS + PnP baseline) | auto RPE (m, °/frame) "
        "| auto ms/frame | auto's models |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    rows = [r for r in report["rows"] if not r.get("map")]
    for seq, depth in dict.fromkeys((r["sequence"], r["depth"]) for r in rows):
        by_mode = {r["mode"]: r for r in rows if (r["sequence"], r["depth"]) == (seq, depth)}
        if "auto" not in by_mode:
            continue
        auto = by_mode["auto"]
        key = "ate_7dof" if depth == DepthKind.NONE else "ate_6dof"

        methods = ", ".join(f"{k} {v}" for k, v in auto["methods"].items() if k != "initial")
        best = min((by_mode[m][f"{key}_m"] for m in ("essential", "pnp") if m in by_mode), default=np.inf)
        mark = "" if auto[f"{key}_m"] <= 1.05 * best else " ✗"
        unit = " (7-DoF)" if depth == DepthKind.NONE else ""
        lines.append(
            f"| {auto['motion']} | `{seq}` | {depth}{unit} | **{_ate(auto, key)}**{mark} "
            f"| {_ate(by_mode.get('essential'), key)} | {_ate(by_mode.get('pnp'), key)} "
            f"| {auto['rpe_m']:.4f}, {auto['rpe_deg']:.3f} | {auto['ms_per_frame_p50']:.0f} | {methods} |"
        )
    return "\n".join(lines) + "\n"


def _ate(r: dict[str, Any] | None, key: str) -> str:
    if r is None:
        return "–"
    pct = r[f"{key}_pct"]
    return f"{r[f'{key}_m']:.4f}" + ("" if pct is None else f" ({pct:.1f} %)")
