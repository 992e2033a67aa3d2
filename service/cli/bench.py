"""``dfvo bench …``: inference, models, service, load, gateway, cluster, flows; the tracker's own
(geometry, bundle, suite, limits) are in :mod:`service.cli.bench_tracking`."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from dfvo_core.synthetic import HANDHELD_MOTIONS
from models.runtime import machine
from service.cli.bench_tracking import (
    cmd_bench_bundle,
    cmd_bench_geometry,
    cmd_bench_limits,
    cmd_bench_scale,
    cmd_bench_suite,
    cmd_bench_tracks,
    handheld_motions,
    suite_modes,
)
from service.cli.common import sizes_arg


def _on_this_machine(cmd: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """Every benchmark says which CPU its figures are from (stderr; the JSON carries it too)."""

    def run(args: argparse.Namespace) -> int:
        m = machine()
        print(f"machine: {m['cpu']}, {m['cores']} cores, {' '.join(m['features']) or 'no AVX2'}", file=sys.stderr)
        return cmd(args)

    return run


def cmd_bench_service(args: argparse.Namespace) -> int:
    from service.bench.service import bench_service

    report = bench_service(args.source, args.kill_after, args.encoding, args.map)
    report |= {"machine": machine()}
    print(json.dumps(report) if args.json else json.dumps(report, indent=2))
    return 0


def cmd_bench_gateway(args: argparse.Namespace) -> int:
    from service.bench.gateway import bench_gateway, bench_gateway_load

    if args.sessions:
        r = bench_gateway_load(args.source, args.sessions, args.frames or 10)
        if not args.json:
            print(json.dumps(r, indent=2))
            return 0
        print(json.dumps(r | {"machine": machine()}))
        return 0
    r = bench_gateway(args.source, args.frames)
    if args.json:
        print(json.dumps(r | {"machine": machine()}))
        return 0
    print(f"dfvo bench gateway: {r['frames']} frames of {r['source']} ({r['depth']} depth, DIS), one at a time, "
          f"nginx in front of {r['replicas']} replicas against one replica straight")  # fmt: skip
    for path in ("direct", "gateway"):
        print(f"  {path:<8} latency p50 {r['latency_ms_p50'][path]:.1f} ms, overhead beyond the pipeline p50 "
              f"{r['overhead_ms_p50'][path]:.2f} ms")  # fmt: skip
    print(f"  the gateway adds p50 {r['gateway_added_ms_p50']:.2f} ms, p90 {r['gateway_added_ms_p90']:.2f} ms a frame")
    return 0


def cmd_bench_cluster(args: argparse.Namespace) -> int:
    from service.bench.cluster import bench_cluster

    r = bench_cluster(args.source, args.sessions, args.frames, None if args.kill_after < 0 else args.kill_after)
    print(json.dumps(r | {"machine": machine()}) if args.json else json.dumps(r, indent=2))
    return 0


def cmd_bench_flows(args: argparse.Namespace) -> int:
    from service.bench.flows import bench_flows

    r = bench_flows(Path(args.data), args.repeats, only=args.only.split(",") if args.only else None)
    if args.json:
        print(json.dumps(r | {"machine": machine()}))
        return 0
    print(f"dfvo bench flows: forward + backward at 640x192 (median of {r['repeats']}), EPE on the shared pairs, "
          "ATE 6-DoF (m) with the default set's depth (KITTI) or the depth images (TUM)")  # fmt: skip
    head = ["flow", "ms", "x medium", "KITTI EPE", "selected EPE", "RubberWhale EPE", *r["sequences"]]
    print(" | ".join(head))
    for row in r["rows"]:
        cells = [row["flow"], f"{row['pair_ms_640x192']:.1f}", f"{row['time_vs_dis_medium']:.2f}",
                 f"{row['kitti_epe_px']:.2f}", f"{row['kitti_selected_epe_px']:.3f}",
                 f"{row['rubberwhale_epe_px']:.3f}"]  # fmt: skip
        cells += [f"{row[s]['ate_6dof_m']:.4f}" if s in row else "-" for s in r["sequences"]]
        print(" | ".join(cells))
    return 0


def cmd_bench_load(args: argparse.Namespace) -> int:
    from service.bench.load import bench_load

    r = bench_load(args.source, args.sessions, args.frames, args.workers,
                   Path(args.model_dir) if args.model_dir else None, args.model_set, args.in_thread)  # fmt: skip
    if args.json:
        print(json.dumps(r | {"machine": machine()}))
        return 0
    print(f"dfvo bench load: {r['sessions']} sessions x {r['frames_per_session']} frames, model set "
          f"'{r['model_set']}', {r['workers']} inference workers, store {r['store']}")  # fmt: skip
    print(f"  pool alone: {r['pool_fps']:.2f} frames/s (before/after: "
          f"{r['pool_fps_before_after'][0]:.2f}/{r['pool_fps_before_after'][1]:.2f}); "
          f"through the service: {r['service_fps']:.2f} frames/s "
          f"({100 * r['service_fraction_of_pool']:.1f} % of the pool)")  # fmt: skip
    print(f"  resident memory, service + workers: peak {r['rss_peak_mb_service_and_workers']:.0f} MB; "
          f"service process growth {r['service_process_growth_mb_per_session']:.1f} MB per session "
          f"(arrays held: {r['cached_mb_per_session']:.1f} MB)")  # fmt: skip
    if "redis_state_bytes_per_session" in r:
        print(f"  Redis: state {r['redis_state_bytes_per_session'] / 1e6:.2f} MB per session, "
              f"{r['redis_bytes_per_frame']:.0f} B per trajectory frame")  # fmt: skip
    if "in_thread" in r:
        alone = r["in_thread"]
        print(f"  the same sessions with depth and flow in the service's request threads (DFVO_WORKERS=0): "
              f"{alone['service_fps']:.2f} frames/s; pooled / in-thread {r['pooled_over_in_thread']:.2f}x "
              f"(in-thread peak {alone['rss_peak_mb_service_and_workers']:.0f} MB)")  # fmt: skip
    if r["errors"]:
        print(f"  errors: {r['errors']}")
    return 0


def cmd_bench_inference(args: argparse.Namespace) -> int:
    from models.bench import bench_inference
    from service.bench.models import kitti_flow_check

    data = Path(args.data)
    check = kitti_flow_check(data) if (data / "flow" / "kitti_pair").is_dir() else None
    if check is None:
        print(f"  ({data / 'flow' / 'kitti_pair'} not found: no flow error on real data)", file=sys.stderr)
    report = bench_inference(
        sizes_arg(args.resolutions), args.frames,
        Path(args.depth_model) if args.depth_model else None, Path(args.flow_model) if args.flow_model else None,
        args.threads, check, args.profile,
    )  # fmt: skip
    if args.json:
        print(json.dumps(report | {"machine": machine()}))
        return 0

    def ms(v: float | None) -> str:
        return f"{'n/a':>7}" if v is None else f"{v:7.1f}"

    print(f"dfvo bench inference: {args.frames} frames per path, medians; fast path: {report['fast_path']}")
    for res, r in report["resolutions"].items():
        print(f"  {res}        depth ms  flow ms  total ms  vs eager")
        for label, key in (("exact FP32 ", ""), ("fast BF16  ", "fast_"), ("fast INT8  ", "int8_"),
                           ("torch eager", "torch_")):  # fmt: skip
            speed = r.get(f"{key}speedup_vs_torch") if key != "torch_" else 1.0
            print(f"    {label}  {ms(r[f'{key}depth_ms'])}  {ms(r[f'{key}flow_ms'])}  {ms(r[f'{key}total_ms'])}"
                  f"  {'' if speed is None else f'{speed:.2f}x'}")  # fmt: skip
        print(f"    INT8 ({r['int8_engine']}) / exact ({r['exact_engine']}): {r['int8_vs_exact_total']:.2f}x the time")
        for other in ("fast", "int8"):
            if r.get(f"{other}_vs_exact_flow_epe_px") is not None:
                print(f"    {other} vs exact: flow mean end-point difference "
                      f"{r[f'{other}_vs_exact_flow_epe_px']:.4f} px (exact's mean flow {r['exact_flow_mean_px']:.3f} "
                      f"px), depth mean relative difference {r[f'{other}_vs_exact_depth_rel']:.4f}")  # fmt: skip
        for graph, paths in r.get("profile", {}).items():
            print(f"    {graph:<13} (OpenVINO per-layer counters) " + "; ".join(
                f"{p}: convolutions {v['convolution_ms']:.1f} ms, the rest {v['other_ms']:.1f} ms"
                for p, v in paths.items()))  # fmt: skip
        for name, c in r.get("flow_check", {}).items():
            print(f"    {name:<5} KITTI flow pair EPE {c['kitti_epe_px']:.3f} px, on the "
                  f"{c['kitti_selected_points_with_gt']} selected points {c['kitti_selected_epe_px']:.3f} px")
    return 0


def cmd_bench_models(args: argparse.Namespace) -> int:
    from models.registry import model_sets, resolve_model_set
    from service.bench.models import bench_models

    model_dir = Path(args.model_dir) if args.model_dir else None
    default = resolve_model_set(args.model_set, model_dir)
    with_flow = None
    if args.flow_set and args.flow_set in model_sets(model_dir):
        with_flow = resolve_model_set(args.flow_set, model_dir)
    result = bench_models(Path(args.data), default, with_flow, args.repeats, vo=not args.no_vo)
    if args.json:
        print(json.dumps(result | {"machine": machine()}))
        return 0
    print(f"dfvo bench models: default set '{result['default_set']}' (flow: {result['default_flow']})")
    for name, r in result["flow"].items():
        print(f"  flow {name:<22} KITTI EPE {r['kitti_epe_px']:6.2f} px, on the {r['kitti_selected_points_with_gt']} "
              f"selected points with GT {r['kitti_selected_epe_px']:5.2f} px; "
              f"RubberWhale EPE {r['rubberwhale_epe_px']:.3f} px")  # fmt: skip
    for name, r in result.get("depth", {}).items():
        print(f"  depth {name}: TUM fr1/xyz abs-rel metric {r['tum_abs_rel_metric']:.3f} (held-out frames "
              f"{r['tum_abs_rel_metric_held_out']:.3f}), median-scaled {r['tum_abs_rel_median_scaled']:.3f} "
              f"(held-out {r['tum_abs_rel_median_scaled_held_out']:.3f}); TUM fr1/rpy metric "
              f"{r['tum_rpy_abs_rel_metric']:.3f}, median-scaled {r['tum_rpy_abs_rel_median_scaled']:.3f}; "
              f"kitti/06 vs stereo BM metric {r['kitti06_abs_rel_metric']:.3f} (held-out "
              f"{r['kitti06_abs_rel_metric_held_out']:.3f}), median-scaled {r['kitti06_abs_rel_median_scaled']:.3f} "
              f"(held-out {r['kitti06_abs_rel_median_scaled_held_out']:.3f})")  # fmt: skip
    if result.get("camera_aware"):
        ratios = result["camera_aware"].items()
        print("  depth / true depth on rendered streets by focal length (fx/width): " + ", ".join(
            f"{k}: {v['raw']:.3f} raw, {v['camera_aware']:.3f} camera-aware" for k, v in ratios))
    for name, r in result["speed_640x192"].items():
        def ms(v: float | None) -> str:
            return "n/a" if v is None else f"{v:.1f}"

        parts = []
        for key in ("exact", "fast", "int8"):
            flow = r[f"{key}_flow_ms"] if r[f"{key}_flow_ms"] is not None else r["dis_flow_ms"]
            label = {"exact": "exact", "fast": "BF16", "int8": "INT8"}[key]
            parts.append(f"{label} {ms(r[f'{key}_depth_ms'])} + {ms(flow if r[f'{key}_total_ms'] else None)} = "
                         f"{ms(r[f'{key}_total_ms'])} ms")  # fmt: skip
        print(f"  speed '{name}' 640x192 (depth + flow): {'; '.join(parts)}; DIS both directions "
              f"{ms(r['dis_flow_ms'])} ms")  # fmt: skip
    for name, paths in result.get("vo", {}).items():
        for key, seqs in paths.items():
            print(f"  VO '{name}' {key}: " + "; ".join(
                f"{seq} ATE 6-DoF {v['ate_6dof_m']:.4f} m, 7-DoF {v['ate_7dof_m']:.4f} m, {v['frames_per_s']:.1f} fps"
                for seq, v in seqs.items()))  # fmt: skip
    return 0


def add_commands(sub: Any) -> None:
    """Register this family's subcommands on the top-level subparsers."""
    b = sub.add_parser("bench", help="benchmarks")
    bsub = b.add_subparsers(dest="bench", required=True)
    bb = bsub.add_parser("bundle", help="the local map's windowed bundle adjustment: SciPy (and GTSAM if installed)")
    bb.add_argument("--windows", type=int, default=8, help="synthetic windows timed")
    bb.add_argument("--keyframes", type=int, default=6, help="keyframes a window")
    bb.add_argument("--points", type=int, default=250, help="points a window")
    bb.add_argument("--iterations", type=int, default=6, help="solver iterations (evaluations for SciPy)")
    bb.add_argument("--json", action="store_true", help="print the report as JSON")
    bb.set_defaults(func=_on_this_machine(cmd_bench_bundle))
    bg = bsub.add_parser("geometry", help="per-frame geometry time, ours vs. reference-style, same run")
    bg.add_argument("--frames", type=int, default=60, help="synthetic frames to track")
    bg.add_argument("--noise-px", type=float, default=0.1, help="Gaussian noise added to the exact flow, pixels")
    bg.add_argument("--json", action="store_true", help="print the report as JSON")
    bg.set_defaults(func=_on_this_machine(cmd_bench_geometry))

    bs = bsub.add_parser("service", help="service vs in-process pipeline: trajectories, overhead, restart, memory")
    bs.add_argument("source", help="a sequence (KITTI with stereo, or TUM RGB-D with its depth images, for metric "
                    "depth)")
    bs.add_argument("--map", action=argparse.BooleanOptionalAction, default=None,
                    help="the local map on or off (default: as the service decides by the depth)")
    bs.add_argument("--kill-after", type=int, default=25, help="kill the service after this frame and resume")
    bs.add_argument("--encoding", choices=["png", "jpeg"], default="png",
                    help="send the dataset's PNG files, or JPEG (quality 95) re-encodings of them")  # fmt: skip
    bs.add_argument("--json", action="store_true", help="print the report as JSON")
    bs.set_defaults(func=_on_this_machine(cmd_bench_service))
    bl = bsub.add_parser("load", help="concurrent sessions through the service vs the inference pool alone")
    bl.add_argument("source", help="a sequence to stream (e.g. ../shared/data/kitti/06_f0000-0050)")
    bl.add_argument("--sessions", type=int, default=4, help="sessions streaming at once")
    bl.add_argument("--frames", type=int, default=8, help="frames per session")
    bl.add_argument("--workers", type=int, default=2, help="inference worker processes")
    bl.add_argument("--model-dir", help="model sets folder (default: the DF-VO networks, random weights)")
    bl.add_argument("--model-set", default="dfvo-random", help="the model set the sessions use")
    bl.add_argument("--in-thread", action="store_true",
                    help="also stream the sessions through a service measuring in its request threads")
    bl.add_argument("--json", action="store_true", help="print the report as JSON")
    bl.set_defaults(func=_on_this_machine(cmd_bench_load))

    bg = bsub.add_parser("gateway", help="what nginx in front of two replicas adds to a frame (needs nginx, redis)")
    bg.add_argument("source", help="a sequence folder (stereo when it has right images)")
    bg.add_argument("--frames", type=int, help="only the first N frames (with --sessions: 10)")
    bg.add_argument("--sessions", type=int, help="N sessions streaming at once through the gateway (the load mode)")
    bg.add_argument("--json", action="store_true", help="print the report as JSON")
    bg.set_defaults(func=_on_this_machine(cmd_bench_gateway))

    bc = bsub.add_parser("cluster", help="sessions on one Redis against a 3-primary Redis Cluster, then a primary "
                         "killed mid-stream (needs redis-server)")  # fmt: skip
    bc.add_argument("source", help="a sequence folder (stereo when it has right images)")
    bc.add_argument("--sessions", type=int, default=8, help="sessions streaming at once")
    bc.add_argument("--frames", type=int, default=50, help="frames per session")
    bc.add_argument("--kill-after", type=int, default=25, help="kill a primary after this frame (-1: no failover)")
    bc.add_argument("--json", action="store_true", help="print the report as JSON")
    bc.set_defaults(func=_on_this_machine(cmd_bench_cluster))

    bf = bsub.add_parser("flows", help="OpenCV's dense flows (DIS presets, Farneback): time, EPE and VO ATE")
    bf.add_argument("--data", default="../shared/data", help="the shared datasets folder")
    bf.add_argument("--repeats", type=int, default=30, help="timed flow pairs per candidate")
    bf.add_argument("--only", help="comma-separated candidates: dis-ultrafast, dis-fast, dis-medium, dis-fine, "
                    "farneback (default: all)")  # fmt: skip
    bf.add_argument("--json", action="store_true", help="print the report as JSON")
    bf.set_defaults(func=_on_this_machine(cmd_bench_flows))

    su = bsub.add_parser("suite", help="every shared sequence × depth kind × tracking mode: ATE, RPE, methods, ms")
    su.add_argument("--data", default="../shared/data", help="the shared datasets folder")
    su.add_argument("--only", help="comma-separated parts of sequence names to run (default: all)")
    su.add_argument("--json", action="store_true", help="print the report as JSON")
    su.add_argument("--plot", help="folder for one trajectory plot per row (PNG)")
    su.add_argument("--cache", default="runs/cache", help="where the synthetic sequences are rendered (once)")
    su.add_argument("--markdown", help="also write the per-motion table (the README's) to this file")
    su.add_argument("--seeds", type=int, default=1, help="runs per row with different RANSAC seeds (medians)")
    su.add_argument("--depth", help="comma-separated depth kinds to run (model, stereo, image, none; default: all)")
    su.add_argument("--from-json", help="report a saved `--json` run instead of running the suite")
    su.add_argument("--config", help="TOML or JSON file every row's configuration starts from (A/B a change)")
    su.add_argument("--modes", type=suite_modes,
                    help="comma-separated modes to run (auto, essential, pnp; default: all three)")  # fmt: skip
    su.add_argument("--map", action="store_true",
                    help="each row with depth also with the local map and its windowed bundle adjustment")
    su.set_defaults(func=_on_this_machine(cmd_bench_suite))
    bli = bsub.add_parser("limits", help="what limits a TUM RGB-D sequence: GT timing, depth timing, blur")
    bli.add_argument("source", help="a TUM RGB-D folder with depth files and ground truth")
    bli.add_argument("--json", action="store_true", help="print the report as JSON")
    bli.set_defaults(func=_on_this_machine(cmd_bench_limits))
    bsc = bsub.add_parser("scale", help="a depth network's scale frame to frame against ground truth: alone and "
                          "through the scale filter")
    bsc.add_argument("source", help="a sequence folder with ground truth (KITTI, TUM, EuRoC)")
    bsc.add_argument("--model-set", default="default", help="the model set whose depth network and flow to run")
    bsc.add_argument("--config", help="TOML or JSON file the configuration starts from (A/B a change)")
    bsc.add_argument("--json", action="store_true", help="print the report as JSON")
    bsc.set_defaults(func=_on_this_machine(cmd_bench_scale))
    bt = bsub.add_parser("tracks", help="the local map against exact ground truth on the synthetic hand-held scenes "
                         "and a synthetic drive")
    bt.add_argument("--only", type=handheld_motions,
                    help=f"comma-separated motions ({', '.join(HANDHELD_MOTIONS)}, street; default: all)")  # fmt: skip
    bt.add_argument("--cache", default="runs/cache", help="where the synthetic sequences are rendered (once)")
    bt.add_argument("--config", help="TOML or JSON file the configuration starts from (A/B a change)")
    bt.add_argument("--json", action="store_true", help="print the report as JSON")
    bt.set_defaults(func=_on_this_machine(cmd_bench_tracks))
    bm = bsub.add_parser("models", help="flow EPE, depth abs-rel and ms per frame: default models and DIS")
    bm.add_argument("--data", default="../shared/data", help="the shared datasets folder")
    bm.add_argument("--model-set", default="default", help="the model set whose depth network to measure")
    bm.add_argument("--flow-set", default="dfvo-s", help="a set whose flow network to measure beside DIS")
    bm.add_argument("--model-dir", default=os.environ.get("DFVO_MODEL_DIR"),
                    help="folder of extra model sets (default: $DFVO_MODEL_DIR)")
    bm.add_argument("--repeats", type=int, default=10, help="timed runs per measurement (the median is reported)")
    bm.add_argument("--no-vo", action="store_true", help="skip the trajectories (kitti/06, 07 per set and path)")
    bm.add_argument("--json", action="store_true", help="print the report as JSON")
    bm.set_defaults(func=_on_this_machine(cmd_bench_models))

    bi = bsub.add_parser("inference", help="ms per frame of depth + flow: exact, fast and PyTorch eager, same run")
    bi.add_argument("--resolutions", default="640x192", help="flow network sizes WxH,… (e.g. 640x192,1248x384)")
    bi.add_argument("--frames", type=int, default=6, help="timed frames per path (the median is reported)")
    bi.add_argument("--depth-model", help="ONNX depth model (default: DF-VO architecture, random weights)")
    bi.add_argument("--flow-model", help="ONNX flow model (default: DF-VO architecture, random weights)")
    bi.add_argument("--threads", type=int, help="intra-op threads (default: all cores)")
    bi.add_argument("--data", default="../shared/data", help="the shared datasets (the KITTI flow pair's EPE)")
    bi.add_argument("--profile", action="store_true", help="where the time goes: convolutions and the rest, per graph")
    bi.add_argument("--json", action="store_true", help="print the report as JSON")
    bi.set_defaults(func=_on_this_machine(cmd_bench_inference))
