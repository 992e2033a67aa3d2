"""``dfvo bench geometry|bundle|suite|limits|tracks|scale``: the tracker's speed and accuracy benchmarks."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from dfvo_core.config import TrackingMode
from models.runtime import machine

__all__ = [
    "cmd_bench_bundle", "cmd_bench_geometry", "cmd_bench_limits", "cmd_bench_scale", "cmd_bench_suite",
    "cmd_bench_tracks", "handheld_motions", "suite_modes",
]  # fmt: skip


def cmd_bench_geometry(args: argparse.Namespace) -> int:
    from service.bench.geometry import bench_geometry

    report = bench_geometry(frames=args.frames, noise_px=args.noise_px)
    if args.json:
        print(json.dumps(report | {"machine": machine()}))
    else:
        print(
            f"dfvo bench geometry: 640x192, {report['num_points']} correspondences, "
            f"flow noise {report['noise_px']} px, "
            f"{report['frames']} frames\n"
            f"  ours      median {report['median_ms']:.2f} ms/frame  {report['stages_ms']}\n"
            f"  reference median {report['reference_median_ms']:.2f} ms/frame  {report['reference_stages_ms']}\n"
            f"  speed-up {report['speedup']:.2f}x; rotation error ours {report['rot_err_deg']:.4f} deg, "
            f"reference {report['reference_rot_err_deg']:.4f} deg"
        )
    return 0


def cmd_bench_bundle(args: argparse.Namespace) -> int:
    from service.bench.bundle import bench_bundle

    r = bench_bundle(args.windows, args.keyframes, args.points, args.iterations)
    if args.json:
        print(json.dumps(r | {"machine": machine()}))
        return 0
    print(f"dfvo bench bundle: {r['windows']} synthetic windows of {r['keyframes']} keyframes × {r['points']} points, "
          f"{r['iterations']} iterations; pose error before {r['error_before_m']:.4f} m (median)")
    for name in ("scipy", "scipy_motion_prior", "gtsam"):
        s = r[name]
        if s is None:
            print(f"  {name:<18} not installed (pip install gtsam): not measured")
        else:
            print(f"  {name:<18} median {s['median_ms']:.1f} ms a window, pose error {s['median_error_m']:.4f} m")
    print(f"  the motion prior takes {r['motion_prior_over_scipy_time']:.2f}× SciPy's time without it")
    if "gtsam_over_scipy_time" in r:
        print(f"  GTSAM takes {r['gtsam_over_scipy_time']:.2f}× SciPy's time")
    return 0


def cmd_bench_tracks(args: argparse.Namespace) -> int:
    from dfvo_core import DfvoConfig
    from service.bench.tracks import bench_tracks

    motions = list(args.only) if args.only else None
    config = DfvoConfig.from_file(args.config) if args.config else None
    r = bench_tracks(motions, Path(args.cache), config)
    if args.json:
        print(json.dumps(r | {"machine": machine()}))
        return 0
    for name, s in r["scenes"].items():
        print(f"  {name}: {s['frames']} frames, {s['keyframes']} keyframes; frame-to-frame error against the "
              "ground truth, median (sum):")  # fmt: skip
        for run in ("front_end", "map"):
            e, label = s[run], run.replace("_", " ")
            print(f"    {label:<9} rotation {e['step_rot_deg_p50']:.3f}° ({e['step_rot_deg_sum']:.2f}°), "
                  f"translation {e['step_trans_mm_p50']:.2f} mm ({e['step_trans_mm_sum']:.1f} mm)")  # fmt: skip
        tracks = ", ".join(f"{key}: {t['error_px_p50']:.3f} / {t['error_px_p90']:.3f} px ({t['tracks']})"
                           for key, t in s["map"]["tracks"].items())  # fmt: skip
        print(f"    the map's tracks against the ground truth, by frames since their keyframe (median / p90): {tracks}")
        hops = ", ".join(f"{key}: {t['error_px_p50']:.3f} / {t['error_px_p90']:.3f} px ({t['tracks']})"
                         for key, t in s["map"]["keyframe_tracks"].items())  # fmt: skip
        print(f"    at each keyframe, from the keyframe before, by frames between them (median / p90): {hops}")
        m = s["map"]
        if m["points_residual_px_p50"] is not None:
            print(f"    the map's points fit a frame to {m['points_residual_px_p50']:.3f} px under its pose and "
                  f"{m['points_residual_truth_pose_px_p50']:.3f} px under the pose ground truth implies (median)")
    return 0


def handheld_motions(text: str) -> tuple[str, ...]:
    from service.bench.tracks import TRACK_SCENES

    chosen = tuple(m for m in text.split(",") if m)
    wrong = [m for m in chosen if m not in TRACK_SCENES]
    if wrong:
        known = ", ".join(TRACK_SCENES)
        raise argparse.ArgumentTypeError(f"unknown motion {', '.join(wrong)}; choose from {known}")
    return chosen


def suite_modes(text: str) -> tuple[TrackingMode, ...]:
    names = {"auto": TrackingMode.HYBRID, "essential": TrackingMode.ESSENTIAL, "pnp": TrackingMode.PNP}
    wrong = [m for m in text.split(",") if m and m not in names]
    if wrong:
        raise argparse.ArgumentTypeError(f"unknown mode {', '.join(wrong)}; choose from {', '.join(names)}")
    return tuple(names[m] for m in text.split(",") if m)


def cmd_bench_suite(args: argparse.Namespace) -> int:
    from dfvo_core import DfvoConfig
    from service.bench.suite import MODES, bench_suite, markdown_table

    def row_line(r: dict[str, Any]) -> None:
        if args.json:
            return

        def pct(v: float | None) -> str:
            return "" if v is None else f" ({v:.2f} %)"

        def share(v: float | None) -> str:
            return "–" if v is None else f"{100 * v:.0f} %"

        methods = ", ".join(f"{k} {v}" for k, v in r["methods"].items())
        mode = r["mode"] + ("+map" if r.get("map") else "")
        print(f"  {r['sequence']:<38} {r['depth']:<6} {mode:<9} ATE 6-DoF {r['ate_6dof_m']:.4f} m"
              f"{pct(r['ate_6dof_pct'])}, 7-DoF {r['ate_7dof_m']:.4f} m{pct(r['ate_7dof_pct'])}, RPE "
              f"{r['rpe_m']:.4f} m / {r['rpe_deg']:.3f} deg, {r['ms_per_frame_p50']:.0f} ms/frame; {methods}; "
              f"metric verdict {r['final_metric_verdict']}: {r['frames_metric']} frames marked metric, "
              f"{share(r['metric_scale_off_25pct_share'])} of them > 25 % off; {r['frames_not_metric']} not, "
              f"{share(r['not_metric_scale_within_10pct_share'])} of them within 10 %", flush=True)  # fmt: skip

    only = [o for o in (args.only or "").split(",") if o]
    if args.from_json:
        report = json.loads(Path(args.from_json).read_text())
    else:
        depths = [d for d in (args.depth or "").split(",") if d] or None
        config = DfvoConfig.from_file(args.config) if args.config else None
        modes = args.modes or ()
        report = bench_suite(Path(args.data), only or None, row_line, Path(args.cache),
                             Path(args.plot) if args.plot else None, args.seeds, depths, config,
                             modes or MODES, args.map)  # fmt: skip
    if args.markdown:
        Path(args.markdown).write_text(markdown_table(report))
        print(f"  table → {args.markdown}", file=sys.stderr)
    if args.json:
        print(json.dumps(report | {"machine": machine()}))
        return 0
    for c in report["auto_vs_fixed"]:
        verdict = "within 5 %" if c["auto_within_5pct"] else "NOT within 5 %"
        print(f"  auto vs the better fixed mode, {c['sequence']} ({c['depth']}, {c['metric']}): {c['auto_m']:.4f} m "
              f"against {c['best_fixed_m']:.4f} m, {verdict}")  # fmt: skip
    for c in report["synthetic_bound"]:
        verdict = "within" if c["within"] else "NOT within"
        print(f"  {c['sequence']} (exact depth, auto): ATE 6-DoF {c['ate_6dof_m']:.4f} m, {verdict} the bound "
              f"{c['bound_m']:.4f} m (2 % of the path or 1 cm)")  # fmt: skip
    for c in report.get("windowed", []):
        kb, kb_max = c["map_bytes_p50"] / 1024, c["map_bytes_max"] / 1024
        print(f"  {c['sequence']} ({c['depth']}, {c['mode']}): front end ATE 6-DoF "
              f"{c['front_end_ate_6dof_m']:.4f} m / 7-DoF {c['front_end_ate_7dof_m']:.4f} m; with the map "
              f"{c['map_ate_6dof_m']:.4f} / {c['map_ate_7dof_m']:.4f} m online, {c['refined_ate_6dof_m']:.4f} / "
              f"{c['refined_ate_7dof_m']:.4f} m adjusted; {c['keyframes']} keyframes, map "
              f"{c['map_ms_p50']:.1f} ms/frame (median), {kb:.0f} KB of checkpoint (at most {kb_max:.0f})")
    for name in report["skipped"]:
        print(f"  skipped: {name}")
    return 0


def cmd_bench_limits(args: argparse.Namespace) -> int:
    from service.bench.limits import bench_limits

    r = bench_limits(Path(args.source))
    if args.json:
        print(json.dumps(r | {"machine": machine()}))
        return 0
    print(f"dfvo bench limits: {r['sequence']}, {r['frames']} frames, auto with its depth files; angular speed "
          f"median {r['angular_speed_deg_per_frame']['median']:.2f}°/frame")  # fmt: skip
    print("  ground truth shifted by: " + ", ".join(
        f"{s['shift_ms']:+d} ms {s['rpe_deg']:.3f}° {s['rpe_mm']:.2f} mm" for s in r["gt_shift"]))  # fmt: skip
    print(f"  depth image to colour image: median {r['depth_offset_ms']['median']:.1f} ms, "
          f"max {r['depth_offset_ms']['max']:.1f} ms")  # fmt: skip
    for key in ("by_sharpness", "by_angular_speed", "by_depth_misregistration_deg"):
        thirds = (f"{t['third']} ({t['key_median']:.2f}) {t['rpe_deg']:.3f}° {t['rpe_mm']:.2f} mm" for t in r[key])
        print(f"  {key.replace('_', ' ')}: " + ", ".join(thirds))
    return 0


def cmd_bench_scale(args: argparse.Namespace) -> int:
    from dfvo_core import DfvoConfig
    from service.bench.scale import bench_scale

    config = DfvoConfig.from_file(args.config) if args.config else None
    r = bench_scale(Path(args.source), config, args.model_set)
    if args.json:
        print(json.dumps(r | {"machine": machine()}))
        return 0

    def stats(s: dict[str, Any]) -> str:
        if not s["n"]:
            return "none"
        lag = f", lag-1 autocorrelation {s['lag1_autocorrelation']:.2f}" if s.get("lag1_autocorrelation") else ""
        return f"mean {s['mean']:+.4f}, std {s['std']:.4f} over {s['n']} frames{lag}"

    print(f"dfvo bench scale: {r['sequence']}, {r['frames']} frames, model set {r['model_set']}; the filter's "
          f"relative σ {r['relative_sigma']}, network σ {r['network_sigma']} (log scale a frame)")  # fmt: skip
    for name in ("network", "filtered"):
        run = r[name]
        ms = run["scale_depth_ms_p50"]
        print(f"  {name}: ATE 6-DoF {run['ate_6dof_m']:.4f} m, 7-DoF {run['ate_7dof_m']:.4f} m"
              + ("" if ms is None else f"; triangulation for the filter {ms:.2f} ms/frame (median)"))  # fmt: skip
        print(f"    scale error log(s/g): {stats(run['scale_log_error'])}")
        if run["network_log_error"]["n"]:
            print(f"    the network's alone: {stats(run['network_log_error'])}")
            print(f"    the relative scale's step error: {stats(run['relative_step_log_error'])}")
    return 0
