"""``dfvo run`` (track a sequence offline) and ``dfvo eval`` (score a trajectory)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dfvo_core import ScaleSource
from dfvo_core.evaluation import Alignment, aligned_positions, evaluate_odometry
from models.recipe import FlowKind
from service.cli.common import (
    DEPTH_CHOICES,
    DEPTH_HELP,
    FLOW_CHOICES,
    FLOW_HELP,
    FORMAT_HELP,
    depth_kind,
    format_metrics,
    frames_arg,
    intrinsics_arg,
    load_config,
    method_counts,
    progress_bar,
)
from service.io.datasets import DatasetError, Sequence
from service.io.trajectory import TrajectoryFormat, pairs_for_eval, read_trajectory

if TYPE_CHECKING:
    from models.recipe import SourceRecipe


def cmd_run(args: argparse.Namespace) -> int:
    from service.io.datasets import open_sequence

    seq = open_sequence(args.source, args.intrinsics)
    if args.frames is not None:
        start, stop, step = args.frames
        if TrajectoryFormat(args.format) is TrajectoryFormat.KITTI and (start, step) != (0, 1):
            raise DatasetError(f"--frames {start}:{'' if stop is None else stop}:{step} with --format kitti: a plain "
                               "KITTI file's line N is frame N; use --format kitti-indexed or tum")  # fmt: skip
        seq = seq.sliced(start, stop, step)
    return track_and_report(seq, args)


def recipe_from_args(seq: Sequence, args: argparse.Namespace) -> SourceRecipe:
    """The run's sources: explicit network files win, then ``--depth`` / ``--flow``, then the model set
    (by default the committed models: the depth network and DIS)."""
    from models.registry import resolve_model_set
    from service.runner import recipe_for

    model_set = resolve_model_set(args.model_set, Path(args.model_dir) if args.model_dir else None)
    return recipe_for(
        seq, depth_kind(args.depth), FlowKind(args.flow or FlowKind.MODEL), model_set,
        Path(args.depth_model) if args.depth_model else None, Path(args.flow_model) if args.flow_model else None,
        args.precision,
    )  # fmt: skip


def track_and_report(seq: Sequence, args: argparse.Namespace) -> int:

    from service.io.plots import plot_trajectory
    from service.runner import (
        build_odometry,
        evaluate_against,
        run_sequence,
        translation_norms_from_gt,
    )

    recipe = recipe_from_args(seq, args)
    config = load_config(args.config)
    if args.map is not None:  # --map / --no-map over the configuration (auto: on for depth images)
        config = config.merged({"map": {"enabled": args.map}})
    threads = None
    if not args.workers:  # depth, flow and tracking run beside each other: each gets a share of the cores
        import cv2  # (the pool's rule, cores / 2): nested threads oversubscribed two cores (README, issue 18)

        threads = max(1, (os.cpu_count() or 1) // 2)
        cv2.setNumThreads(threads)
    vo = build_odometry(seq, recipe, config, threads=threads)
    depth, flow_name = recipe.depth, recipe.flow_source_name
    gt_norms = translation_norms_from_gt(seq, Path(args.gt_scale)) if args.gt_scale else None
    cam = vo.camera_work
    print(
        f"dfvo run: {seq.kind} '{seq.name}', {len(seq)} frames, {seq.camera.width}x{seq.camera.height} → "
        f"{cam.width}x{cam.height} (fx {cam.fx:.2f} fy {cam.fy:.2f} cx {cam.cx:.2f} cy {cam.cy:.2f}"
        f"{', undistorted' if seq.camera.is_distorted else ''}); depth {depth}, flow {flow_name}"
        f"{', translation length from ground truth' if gt_norms is not None else ''}",
        file=sys.stderr,
    )
    runners = [getattr(src, "runner", None) for src in (vo.depth_source, vo.flow_source)]
    engines = sorted({r.backend for r in runners if r is not None})
    if engines:  # which inference path runs here (what the machine supports decides for auto)
        from models.runtime import resolve_precision

        path, why = resolve_precision(args.precision)
        print(f"  networks: {args.precision} → {path} path on {', '.join(engines)} ({why})", file=sys.stderr)
    out = Path(args.out)
    pool = None
    if args.workers:
        from models.pool import InferencePool

        pool = InferencePool(recipe, workers=args.workers, max_pending=4 * args.workers)
        print(f"  inference in {args.workers} worker process(es), {pool.threads} thread(s) each", file=sys.stderr)
    bar = progress_bar(len(seq), args.quiet)
    start, cpu_start = time.perf_counter(), time.process_time()
    try:
        summary = run_sequence(
            seq, vo, depth, out, TrajectoryFormat(args.format), gt_norms, lambda r: bar.update(), pool
        )
    finally:
        bar.close()
        if pool is not None:
            pool.close()
    results = summary.results
    wall_s, cpu_s = time.perf_counter() - start, time.process_time() - cpu_start
    ms = np.median([sum(r.timings_ms.values()) for r in results[1:]]) if len(results) > 1 else 0.0
    metric = any(r.metric for r in results)
    relative = any(r.scale_source is ScaleSource.RELATIVE for r in results)
    print(f"  {len(results)} poses → {out} ({args.format}); diagnostics → {summary.diagnostics_path}")
    if summary.refined_path is not None:
        keyframes = sum(r.keyframe for r in results)
        map_ms = np.median([r.timings_ms.get("map", 0.0) for r in results])
        kb = [r.map_bytes / 1024 for r in results]
        revisits = sum(r.revisited_keyframe is not None for r in results)
        print(f"  local map: {keyframes} keyframes ({revisits} returned to an older one), median {map_ms:.1f} ms/frame "
              "for the map and its adjustment, "
              f"{np.median(kb):.0f} KB of checkpoint a frame (at most {max(kb):.0f} KB); "
              f"the adjusted trajectory → {summary.refined_path}")
    depth_scaled = any(r.scale_source in (ScaleSource.DEPTH, ScaleSource.PNP) for r in results)
    scale = ("metric" if metric else "relative (monocular, one unknown factor)" if relative
             else "the depth's metres, not confirmed" if depth_scaled else "unknown (no depth)")  # fmt: skip
    verdict = results[-1].metric_verdict if results else None
    if verdict is not None and not relative:  # the session's verdict on its metres (dfvo_core.metric_check)
        marked = sum(r.metric for r in results)
        scale += f"; metres {verdict} at the end ({marked} of {len(results)} frames marked metric)"
    print(f"  methods: {method_counts(results)}; median {ms:.1f} ms/frame of work; scale {scale}")
    lanes = "worker processes" if pool else "two threads"
    print(f"  {len(results)} frames in {wall_s:.2f} s ({cpu_s:.2f} s of CPU in this process, {os.cpu_count()} "
          f"cores): {len(results) / wall_s:.2f} frames/s end to end (reading, depth and flow on {lanes} of their "
          "own, tracking, writing)")  # fmt: skip
    gt = seq.ground_truth
    if args.gt:
        gt = {int(e.key): e.T_w_c for e in read_trajectory(args.gt)}
    if not gt:
        xyz = np.array([r.T_w_cur[:3, 3] for r in results])
        plot = plot_trajectory(out.with_suffix(".png"), xyz, None, f"dfvo {seq.name}", metric=metric)
        print(f"  no ground truth; plot → {plot}")
        return 0
    aligns = (Alignment.NONE, Alignment.SIX_DOF, Alignment.SEVEN_DOF)
    metrics = {a: evaluate_against(gt, results, a) for a in aligns}
    for m in metrics.values():
        print(format_metrics(m))
    align = Alignment(args.plot_align)
    pred = {float(r.frame_index): r.T_w_cur for r in results if r.frame_index in gt}
    est_xyz, gt_xyz = aligned_positions({float(k): v for k, v in gt.items()}, pred, align)
    ate = metrics[align].ate if align in metrics else evaluate_against(gt, results, align).ate
    title = f"dfvo {seq.name} (depth {depth}, flow {flow_name})"
    plot = plot_trajectory(out.with_suffix(".png"), est_xyz, gt_xyz, title, f"ATE ({align}) {ate:.3f} m")
    print(f"  plot → {plot}")
    if args.json:
        print(json.dumps({str(a): m.as_dict() for a, m in metrics.items()}))
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    pairs = pairs_for_eval(read_trajectory(args.gt), read_trajectory(args.pred), args.pred)
    gt, pred = pairs.gt, pairs.pred
    align = Alignment(args.align)
    m = evaluate_odometry(gt, pred, align)
    if pairs.warning:
        print(f"dfvo eval: warning: {pairs.warning}", file=sys.stderr)
    if args.json:
        d = m.as_dict()
        keys = ("t_err", "r_err", "ate", "rpe_m", "rpe_deg", "num_frames", "path_length_m")
        print(json.dumps({k: d[k] for k in keys} | {"ground_truth_poses": len(gt), "paired": pairs.how}))
    else:
        print(f"dfvo eval: {args.pred} against {args.gt}: {len(pred)} poses paired {pairs.how}")
        print(format_metrics(m))
    if args.plot:
        from service.io.plots import plot_trajectory

        est_xyz, gt_xyz = aligned_positions(gt, pred, align)
        path = plot_trajectory(
            Path(args.plot), est_xyz, gt_xyz, f"{Path(args.pred).name}", f"ATE ({align}) {m.ate:.3f} m"
        )
        if not args.json:
            print(f"  plot → {path}")
    return 0


def add_commands(sub: Any) -> None:
    """Register this family's subcommands on the top-level subparsers."""
    r = sub.add_parser("run", help="track a sequence offline and write its trajectory")
    r.add_argument("source", help="KITTI / TUM / EuRoC folder, image folder or video file")
    r.add_argument("--out", required=True, help="trajectory file to write")
    r.add_argument("--format", choices=[f.value for f in TrajectoryFormat], default="kitti", help=FORMAT_HELP)
    r.add_argument(
        "--depth", choices=DEPTH_CHOICES, default="model", help=DEPTH_HELP,
    )  # fmt: skip
    r.add_argument("--flow", choices=FLOW_CHOICES, default="model", help=FLOW_HELP)
    r.add_argument("--model-set", default="default", help="named depth + flow models (see `dfvo models list`)")
    r.add_argument("--model-dir", default=os.environ.get("DFVO_MODEL_DIR"),
                   help="folder of extra model sets, one sub-folder each (default: $DFVO_MODEL_DIR)")
    r.add_argument("--config", help="TOML or JSON file overriding any part of the configuration")
    r.add_argument("--intrinsics", type=intrinsics_arg, help="fx,fy,cx,cy[,k1,k2,p1,p2,k3] at the native image size")
    r.add_argument("--frames", type=frames_arg, metavar="START:STOP[:STEP]",
                   help="track only these frames (a Python slice of the sequence: 100:400, 0:300:2); they keep "
                   "their indices, and the evaluation covers them only")  # fmt: skip
    r.add_argument("--gt-scale", help="ground-truth trajectory: take each frame's translation length from it")
    r.add_argument("--gt", help="ground-truth trajectory for the final evaluation (else the dataset's own)")
    r.add_argument("--plot-align", choices=[a.value for a in Alignment], default="none",
                   help="alignment of the plot written beside --out (<out>.png) against ground truth")  # fmt: skip
    r.add_argument("--json", action="store_true", help="also print the metrics as JSON")
    r.add_argument("--depth-model", help="ONNX depth model (a file meeting the model contract)")
    r.add_argument("--flow-model", help="ONNX flow model: a flow_features file (its decoder beside it) or flow_pair")
    r.add_argument(
        "--workers", type=int, default=0,
        help="measure depth and flow in N worker processes, ahead of the geometry (0: in-process)",
    )  # fmt: skip
    r.add_argument(
        "--precision",
        choices=["exact", "fast", "auto", "bf16", "int8"],
        default=os.environ.get("DFVO_PRECISION", "exact"),
        help="exact: FP32 (OpenVINO on CPU when installed, else ONNX Runtime; DFVO_EXACT_ENGINE picks); "
        "fast (= auto): BF16 via OpenVINO where the CPU has it, else the models' INT8 variants, else exact; "
        "bf16, int8: that path or an error (default: $DFVO_PRECISION or exact)",
    )
    r.add_argument("--map", action=argparse.BooleanOptionalAction, default=None,
                   help="keep a local map with windowed bundle adjustment, or not (needs depth; default: the [map] "
                   "configuration, whose auto keeps one for depth images)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=cmd_run)

    e = sub.add_parser("eval", help="KITTI-protocol metrics of a trajectory against ground truth")
    e.add_argument("--gt", required=True, help="ground-truth trajectory (KITTI poses.txt or TUM groundtruth.txt)")
    e.add_argument("--pred", required=True, help="estimated trajectory (KITTI, KITTI indexed or TUM)")
    e.add_argument("--align", choices=[a.value for a in Alignment], default="none",
                   help="none (anchored at the first frame), scale, 6dof or 7dof (Umeyama) before the metrics")
    e.add_argument("--json", action="store_true", help="print the metrics as JSON")
    e.add_argument("--plot", help="write a PNG plot here")
    e.set_defaults(func=cmd_eval)
