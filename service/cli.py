"""The ``dfvo`` command: run, eval, bench geometry, demo."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dfvo_core import DfvoConfig, DfvoError, FrameResult, ScaleSource
from dfvo_core.evaluation import Alignment, OdometryMetrics, aligned_positions, evaluate_odometry
from models.registry import UnknownModelSetError
from service.datasets import Sequence
from service.trajectory_io import TrajectoryFormat, format_pose_line, pairs_for_eval, read_trajectory

if TYPE_CHECKING:
    from service.protocol import StreamMessage
    from service.runner import DepthKind, FlowKind

__all__ = ["main"]


def _intrinsics(text: str) -> list[float]:
    """``--intrinsics``: fx,fy,cx,cy and up to five distortion values, all numbers."""
    expected = "expected fx,fy,cx,cy[,k1,k2,p1,p2,k3] (4 to 9 comma-separated numbers)"
    try:
        values = [float(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{expected}, got {text!r}") from exc
    if not 4 <= len(values) <= 9:
        raise argparse.ArgumentTypeError(f"{expected}, got {len(values)} in {text!r}")
    if not (values[0] > 0 and values[1] > 0):
        raise argparse.ArgumentTypeError(f"fx and fy must be positive, got {text!r}")
    return values


def _sizes(text: str) -> list[tuple[int, int]]:
    """``"640x192,1248x384"`` → [(640, 192), (1248, 384)]."""
    try:
        pairs = [r.lower().split("x") for r in text.split(",") if r]
        return [(int(w), int(h)) for w, h in pairs]
    except ValueError as exc:
        raise DfvoError(f"resolutions are WxH,WxH…, got {text!r}") from exc


def _format_metrics(m: OdometryMetrics) -> str:
    def f(v: float | None, unit: str, digits: int = 4) -> str:
        return "n/a (path < 100 m)" if v is None else f"{v:.{digits}f} {unit}"

    share = f", {100 * m.ate / m.path_length_m:.2f} % of it" if m.path_length_m > 1.0 else ""
    scale = f", scale {m.scale:.4f}" if m.scale != 1.0 else ""
    return (
        f"  align {m.alignment}: ATE {m.ate:.4f} m over {m.num_frames} frames ({m.path_length_m:.2f} m path{share})\n"
        f"    t_err {f(m.t_err, '%')}, r_err {f(m.r_err, 'deg/100m')}, "
        f"RPE {m.rpe_m:.4f} m / {m.rpe_deg:.4f} deg (worst {m.rpe_deg_max:.3f} deg){scale}"
    )


def _load_config(path: str | None) -> DfvoConfig:
    return DfvoConfig.from_file(path) if path else DfvoConfig()


def _method_counts(results: list[FrameResult]) -> str:
    counts: dict[str, int] = {}
    for r in results:
        counts[str(r.method)] = counts.get(str(r.method), 0) + 1
    return ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))


def cmd_run(args: argparse.Namespace) -> int:
    from service.datasets import open_sequence

    seq = open_sequence(args.source, args.intrinsics)
    return _track_and_report(seq, args)


def _sources_from_args(args: argparse.Namespace) -> tuple[DepthKind, FlowKind, Path | None, Path | None]:
    """(depth kind, DIS preset kind, depth model, flow model): explicit files win, then ``--depth`` /
    ``--flow``, then the model set (by default the committed models: depth network + DIS)."""
    from models.registry import resolve_model_set
    from service.runner import DepthKind, FlowKind

    model_set = resolve_model_set(args.model_set, Path(args.model_dir) if args.model_dir else None)
    depth_model = Path(args.depth_model) if args.depth_model else None
    if depth_model is None and args.depth == "model":
        depth_model = model_set.depth
        if depth_model is None:
            raise SystemExit(f"dfvo: model set '{model_set.name}' has no depth model; pick --depth none|stereo|files")
    flow_model = Path(args.flow_model) if args.flow_model else None
    flow = args.flow
    if flow_model is None and flow in (None, "model"):
        flow_model = model_set.flow
        if flow == "model" and flow_model is None:
            raise SystemExit(f"dfvo: model set '{model_set.name}' has no flow model; pick --flow dis")
    for path in (depth_model, flow_model):
        if path is not None and not path.is_file():
            raise SystemExit(f"dfvo: model file {path} does not exist")
    depth = DepthKind.NONE if args.depth == "model" else DepthKind(args.depth)
    return depth, FlowKind(flow if flow not in (None, "model") else "dis"), depth_model, flow_model


def _track_and_report(seq: Sequence, args: argparse.Namespace) -> int:

    from service.plots import plot_trajectory
    from service.runner import (
        DepthKind,
        build_odometry,
        evaluate_against,
        run_sequence,
        translation_norms_from_gt,
    )

    depth_kind, flow_kind, depth_model, flow_model = _sources_from_args(args)
    vo, depth = build_odometry(
        seq, depth_kind, flow_kind, _load_config(args.config), depth_model, flow_model, args.precision
    )  # fmt: skip
    flow_name = flow_model.name if flow_model else str(flow_kind)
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
        print(f"  networks: {args.precision} path on {', '.join(engines)}", file=sys.stderr)
    out = Path(args.out)
    pool = None
    if args.workers:
        from models.pool import InferencePool
        from service.runner import pool_spec

        spec = pool_spec(seq, depth if depth is not DepthKind.MODEL else DepthKind.NONE, flow_kind,
                         depth_model, flow_model, args.precision)  # fmt: skip
        pool = InferencePool(spec, workers=args.workers, max_pending=4 * args.workers)
        print(f"  inference in {args.workers} worker process(es), {pool.threads} thread(s) each", file=sys.stderr)
    bar = _progress(len(seq), args.quiet)
    try:
        summary = run_sequence(
            seq, vo, depth, out, TrajectoryFormat(args.format), gt_norms, lambda r: bar.update(), pool
        )
    finally:
        bar.close()
        if pool is not None:
            pool.close()
    results = summary.results
    ms = np.median([sum(r.timings_ms.values()) for r in results[1:]]) if len(results) > 1 else 0.0
    metric = any(r.metric for r in results)
    relative = any(r.scale_source is ScaleSource.RELATIVE for r in results)
    print(f"  {len(results)} poses → {out} ({args.format}); diagnostics → {summary.diagnostics_path}")
    scale = "metric" if metric else ("relative (monocular, one unknown factor)" if relative else "unknown (no depth)")
    print(f"  methods: {_method_counts(results)}; median {ms:.1f} ms/frame; scale {scale}")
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
        print(_format_metrics(m))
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
        print(_format_metrics(m))
    if args.plot:
        from service.plots import plot_trajectory

        est_xyz, gt_xyz = aligned_positions(gt, pred, align)
        path = plot_trajectory(
            Path(args.plot), est_xyz, gt_xyz, f"{Path(args.pred).name}", f"ATE ({align}) {m.ate:.3f} m"
        )
        if not args.json:
            print(f"  plot → {path}")
    return 0


def cmd_bench_geometry(args: argparse.Namespace) -> int:
    from service.bench import bench_geometry

    report = bench_geometry(frames=args.frames, noise_px=args.noise_px)
    if args.json:
        print(json.dumps(report))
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


def _need_torch() -> None:
    try:
        import torch  # noqa: F401
    except ImportError as exc:
        raise DfvoError("this command needs PyTorch: pip install -e '.[torch]'") from exc


def cmd_export_models(args: argparse.Namespace) -> int:
    _need_torch()
    from models.export.convert import export_models

    if not args.flow and not args.depth:
        raise DfvoError("give --flow, --depth or both")
    report = export_models(
        Path(args.flow) if args.flow else None, Path(args.depth) if args.depth else None, Path(args.out),
        _sizes(args.resolutions), args.depth_multiplier,
    )  # fmt: skip
    for path in report.files:
        print(f"  wrote {path}")
    for name, err in report.parity.items():
        print(f"  parity ONNX vs PyTorch {name}: relative error {err:.2e}")
    return 0


def cmd_verify_reference(args: argparse.Namespace) -> int:
    _need_torch()
    from models.export.reference import verify_reference

    report = verify_reference(Path(args.folder))
    if args.json:
        keys = ("liteflownet", "monodepth2", "passed", "bounds", "failures")
        print(json.dumps({k: report[k] for k in keys}))
    else:
        print("dfvo models verify-reference: relative error (max |Δ| / max |reference|) of the outputs DF-VO uses")
        print(f"  liteflownet (flow level 1): {report['liteflownet']:.3e}")
        print(f"  monodepth2 (disparity, scale 0): {report['monodepth2']:.3e}")
        for net, errs in report["details"].items():
            print(f"  {net} all outputs: " + ", ".join(f"{k} {v:.1e}" for k, v in errs.items()))
        for net, bounds in report["bounds"].items():
            print(f"  {net} bounds (4 × noise floor): " + ", ".join(f"{k} {v:.1e}" for k, v in bounds.items()))
        print("  (_reuse_path: what the exported graphs compute, per-image terms reused; _float64: the definitions\n"
              "   in float64; a bound is 4 × (this CPU's float32 rounding + the float16 storage of monodepth2's\n"
              "   BatchNorm statistics), measured per tensor, so it holds on any CPU and fails for a wrong network)")
        for line in report["failures"]:
            print(f"  FAILED {line}")
        print("  passed" if report["passed"] else "  FAILED: the definitions do not reproduce the reference vectors")
    return 0 if report["passed"] else 1


def cmd_reference_checkpoints(args: argparse.Namespace) -> int:
    _need_torch()
    from models.export.convert import save_reference_checkpoints

    flow, depth = save_reference_checkpoints(Path(args.folder), Path(args.out))
    print(f"  wrote {flow} and {depth}/encoder.pth, depth.pth")
    return 0


def cmd_bench_service(args: argparse.Namespace) -> int:
    from service.bench_service import bench_service

    report = bench_service(args.source, args.kill_after, args.encoding)
    print(json.dumps(report) if args.json else json.dumps(report, indent=2))
    return 0


def cmd_bench_load(args: argparse.Namespace) -> int:
    from service.bench_load import bench_load

    r = bench_load(args.source, args.sessions, args.frames, args.workers,
                   Path(args.model_dir) if args.model_dir else None, args.model_set)  # fmt: skip
    if args.json:
        print(json.dumps(r))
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
    if r["errors"]:
        print(f"  errors: {r['errors']}")
    return 0


def cmd_bench_inference(args: argparse.Namespace) -> int:
    from models.bench import bench_inference

    report = bench_inference(
        _sizes(args.resolutions), args.frames,
        Path(args.depth_model) if args.depth_model else None, Path(args.flow_model) if args.flow_model else None,
        args.threads,
    )  # fmt: skip
    if args.json:
        print(json.dumps(report))
        return 0

    def ms(v: float | None) -> str:
        return "n/a" if v is None else f"{v:7.1f}"

    print(f"dfvo bench inference: {args.frames} frames per path, medians; fast path: {report['fast_path']}")
    for res, r in report["resolutions"].items():
        print(f"  {res}        depth ms  flow ms  total ms  vs eager")
        for label, key in (("exact FP32 ", ""), ("fast BF16  ", "fast_"), ("torch eager", "torch_")):
            speed = r.get(f"{key}speedup_vs_torch") if key != "torch_" else 1.0
            print(f"    {label}  {ms(r[f'{key}depth_ms'])}  {ms(r[f'{key}flow_ms'])}  {ms(r[f'{key}total_ms'])}"
                  f"  {'' if speed is None else f'{speed:.2f}x'}")  # fmt: skip
        if r.get("fast_vs_exact_flow_epe_px") is not None:
            print(f"    fast vs exact flow: mean end-point difference {r['fast_vs_exact_flow_epe_px']:.4f} px")
    return 0


def _progress(total: int, quiet: bool) -> Any:
    """A progress bar on stderr; in logs (no terminal) an update every 10 s at most."""
    from tqdm import tqdm

    tty = sys.stderr.isatty()
    return tqdm(total=total or None, unit="frame", disable=quiet, file=sys.stderr,
                mininterval=0.1 if tty else 10.0, ascii=not tty)  # fmt: skip


def _messages(seq: Sequence, depth: str) -> Iterator[StreamMessage]:
    """Frames of a dataset as protocol messages: the files' own bytes (no re-encoding); video frames as PNG."""
    import cv2

    from service.protocol import StreamMessage

    if seq.frame_iter is not None:
        for f in seq.frames():
            yield StreamMessage(f.index, f.timestamp, cv2.imencode(".png", f.image)[1].tobytes())
        return
    for spec in seq.specs:
        assert spec.image is not None
        right = spec.right_image.read_bytes() if depth == "stereo" and spec.right_image else None
        depth_bytes = spec.depth.read_bytes() if depth == "image" and spec.depth else None
        yield StreamMessage(spec.index, spec.timestamp, spec.image.read_bytes(), right, depth_bytes)


def cmd_stream(args: argparse.Namespace) -> int:
    from service.datasets import open_sequence

    seq = open_sequence(args.source, args.intrinsics)
    answers = _stream(seq, args)
    _report_answers(seq, args, answers, f"dfvo stream {seq.name} (depth {args.depth}, flow {args.flow})")
    return 0 if all("error" not in r for r in answers) else 1


def _stream(seq: Sequence, args: argparse.Namespace) -> list[dict[str, Any]]:
    """Create a session for ``seq`` on the service at ``args.url``, stream every frame, write the poses."""

    from service.client import DfvoClient
    from service.runner import DepthKind, resolve_depth
    from service.schemas import CameraIn

    if args.depth == "model":
        mode = "model"
    else:
        kind = resolve_depth(seq, DepthKind(args.depth))
        mode = {DepthKind.STEREO: "stereo", DepthKind.FILES: "image"}.get(kind, "none")
    cam = seq.camera
    body: dict[str, object] = {
        "camera": CameraIn.of(cam).model_dump(), "depth": mode, "flow": args.flow, "model_set": args.model_set,
    }  # fmt: skip
    if mode == "stereo":
        body["stereo_baseline_m"] = seq.baseline_m
    if mode == "image":
        body["depth_scale"] = seq.depth_scale
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    answers: list[dict[str, Any]] = []
    with DfvoClient(args.url, api_key=args.api_key) as client:
        sid = client.create_session(body)
        print(f"dfvo stream: {seq.kind} '{seq.name}' → {args.url} session {sid} ({args.transport}, depth {mode})",
              file=sys.stderr)  # fmt: skip
        messages = _messages(seq, mode)
        results = (
            client.stream(sid, messages) if args.transport == "ws" else (client.post_frame(sid, m) for m in messages)
        )
        with (
            out.open("w") as fh,
            _progress(len(seq), args.quiet) as bar,
        ):
            for r in results:
                bar.update()
                answers.append(r)
                if "error" in r:
                    print(f"  frame {r.get('frame_index')}: {r['error']}: {r['detail']}", file=sys.stderr)
                    continue
                T = np.array(r["pose"]["T_w_c"])
                stamp = r["timestamp"] if r["timestamp"] is not None else float(r["frame_index"])
                fh.write(format_pose_line(T, TrajectoryFormat(args.format), stamp) + "\n")
        good = [r for r in answers if "error" not in r]
        if args.format == TrajectoryFormat.KITTI and len(good) < len(answers):
            # line N of a KITTI file is frame N: with frames missing only the indexed form pairs right
            with out.open("w") as fh:
                for r in good:
                    T = np.array(r["pose"]["T_w_c"])
                    fh.write(format_pose_line(T, TrajectoryFormat.KITTI_INDEXED, None, int(r["frame_index"])) + "\n")
            print(f"  warning: {len(answers) - len(good)} frames failed, so {out} is written as kitti-indexed "
                  "(frame index, then the 12 numbers: dfvo eval pairs it by index)", file=sys.stderr)  # fmt: skip
        print(f"  {len(good)} poses → {out} (session {sid})")
    return answers


def _limit_malloc_arenas(arenas: int = 2) -> None:
    """glibc gives each thread that allocates its own heap arena (up to 8 per core), and each keeps what
    its frames freed: with the request thread pool, resident memory grows with concurrency rather than
    with what the sessions hold. Two arenas is the usual setting for Python services (MALLOC_ARENA_MAX;
    an explicit environment setting wins). No-op off glibc."""
    import ctypes
    import ctypes.util

    if "MALLOC_ARENA_MAX" in os.environ or not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt(-8, arenas)  # M_ARENA_MAX
    except (OSError, AttributeError):
        pass


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from service.main import create_app

    _limit_malloc_arenas()

    # per-message deflate would spend ~10 ms per frame compressing already-compressed PNG/JPEG bytes
    uvicorn.run(create_app(), host=args.host, port=args.port, log_level="info", ws_per_message_deflate=False)
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    """Train the default depth or flow network from scratch and export it with its contract."""
    from models.registry import DEPTH_FILE, FLOW_FILE
    from models.training.export import export_trained_depth, export_trained_flow
    from service.training import train_default_depth, train_default_flow

    shared, out = Path(args.shared), Path(args.out)
    args.steps = args.steps or (1000 if args.network == "depth" else 2400)
    if not (shared / "data").is_dir():
        raise SystemExit(f"dfvo train: {shared / 'data'} not found (the shared datasets are read in place)")
    provenance = {"recipe": f"dfvo train {args.network} --steps {args.steps} --seed {args.seed}",
                  "seed": str(args.seed), "steps": str(args.steps)}  # fmt: skip
    if args.network == "depth":
        state = train_default_depth(shared, out, args.steps, args.seed, args.threads)
        onnx_path = export_trained_depth(state, out / DEPTH_FILE, "dfvo-depth-s", provenance)
    else:
        state = train_default_flow(shared, out, args.steps, args.seed, args.threads)
        onnx_path = export_trained_flow(state, out / FLOW_FILE, "dfvo-flow-s", provenance)
    print(f"dfvo train {args.network}: {state} → {onnx_path}")
    return 0


def cmd_models_list(args: argparse.Namespace) -> int:
    from models.registry import model_sets

    for ms in model_sets(Path(args.model_dir) if args.model_dir else None).values():
        depth = ms.depth.name if ms.depth else "-"
        flow = ms.flow.name if ms.flow else "DIS (medium)"
        print(f"{ms.name:<12} depth {depth:<28} flow {flow:<28} {ms.description}")
    return 0


def cmd_bench_models(args: argparse.Namespace) -> int:
    from models.registry import model_sets, resolve_model_set
    from service.bench_models import bench_models

    model_dir = Path(args.model_dir) if args.model_dir else None
    default = resolve_model_set(args.model_set, model_dir)
    with_flow = None
    if args.flow_set and args.flow_set in model_sets(model_dir):
        with_flow = resolve_model_set(args.flow_set, model_dir)
    result = bench_models(Path(args.data), default, with_flow, args.repeats)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"dfvo bench models: default set '{result['default_set']}' (flow: {result['default_flow']})")
    for name, r in result["flow"].items():
        print(f"  flow {name:<22} KITTI EPE {r['kitti_epe_px']:6.2f} px, on the {r['kitti_selected_points_with_gt']} "
              f"selected points with GT {r['kitti_selected_epe_px']:5.2f} px; "
              f"RubberWhale EPE {r['rubberwhale_epe_px']:.3f} px")  # fmt: skip
    for name, r in result.get("depth", {}).items():
        print(f"  depth {name}: TUM abs-rel (median-scaled) {r['tum_abs_rel_median_scaled']:.3f} "
              f"(held-out frames {r['tum_abs_rel_median_scaled_held_out']:.3f}); kitti/06 vs stereo BM "
              f"{r['kitti06_abs_rel_median_scaled']:.3f} median-scaled "
              f"(held-out {r['kitti06_abs_rel_median_scaled_held_out']:.3f}), metric "
              f"{r['kitti06_abs_rel_metric']:.3f} (held-out {r['kitti06_abs_rel_metric_held_out']:.3f})")  # fmt: skip
    for name, r in result["speed_640x192"].items():
        def ms(v: float | None) -> str:
            return "n/a" if v is None else f"{v:.1f}"

        print(f"  speed '{name}' 640x192: exact depth {ms(r['exact_depth_ms'])} + flow "
              f"{ms(r['exact_flow_ms'] if r['exact_flow_ms'] is not None else r['dis_flow_ms'])} = "
              f"{ms(r['exact_total_ms'])} ms; fast {ms(r['fast_depth_ms'])} + "
              f"{ms(r['fast_flow_ms'] if r['fast_flow_ms'] is not None else r['dis_flow_ms'])} = "
              f"{ms(r['fast_total_ms'])} ms; DIS both directions {ms(r['dis_flow_ms'])} ms")  # fmt: skip
    return 0


def cmd_openapi(args: argparse.Namespace) -> int:
    from service.main import create_app
    from service.settings import Settings
    from service.store import MemoryStore

    doc = create_app(Settings(), MemoryStore()).openapi()
    Path(args.out).write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    print(f"  wrote {args.out} ({len(doc['paths'])} paths)")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """The main job: render the demo drive, bring the service up, stream it through, report accuracy."""
    from service.datasets import open_sequence
    from service.demo import local_service, render_demo_sequence

    root = Path(args.out)
    print(f"dfvo demo: rendering a {args.frames}-frame synthetic stereo drive into {root / 'sequence'}",
          file=sys.stderr)  # fmt: skip
    seq = open_sequence(render_demo_sequence(root / "sequence", args.frames))
    args.out = str(root / "trajectory.txt")
    if args.offline:
        return _track_and_report(seq, args)

    with local_service() as (url, store):
        print(f"  service up at {url} (store: {store}); streaming over the WebSocket", file=sys.stderr)
        args.url, args.transport, args.api_key = url, "ws", None
        answers = _stream(seq, args)
    _report_answers(seq, args, answers, "dfvo demo through the service (stereo depth, DIS flow)")
    return 0


def _report_answers(seq: Sequence, args: argparse.Namespace, answers: list[dict[str, Any]], title: str) -> None:
    """Methods, accuracy against the sequence's ground truth (when it has one) and a plot of what a
    service answered, keyed by the frame indices it answered for."""
    from service.plots import plot_trajectory

    good = [r for r in answers if "error" not in r]
    methods: dict[str, int] = {}
    for r in good:
        methods[str(r.get("method"))] = methods.get(str(r.get("method")), 0) + 1
    print(f"  methods: {', '.join(f'{k} {v}' for k, v in sorted(methods.items()))}")
    pred = {float(r["frame_index"]): np.array(r["pose"]["T_w_c"]) for r in good}
    gt = {float(k): v for k, v in (seq.ground_truth or {}).items() if float(k) in pred}
    plot_path = Path(args.out).with_suffix(".png")
    if len(gt) < 2:
        xyz = np.array([T[:3, 3] for T in pred.values()]).reshape(-1, 3)
        print(f"  no ground truth; trajectory → {args.out}; plot → {plot_trajectory(plot_path, xyz, None, title)}")
        return
    pred = {k: v for k, v in pred.items() if k in gt}
    metrics = {a: evaluate_odometry(gt, pred, a) for a in (Alignment.NONE, Alignment.SIX_DOF, Alignment.SEVEN_DOF)}
    for m in metrics.values():
        print(_format_metrics(m))
    est_xyz, gt_xyz = aligned_positions(gt, pred, Alignment.NONE)
    plot = plot_trajectory(plot_path, est_xyz, gt_xyz, title, f"ATE (none) {metrics[Alignment.NONE].ate:.3f} m")
    print(f"  trajectory → {args.out}; plot → {plot}")
    if getattr(args, "json", False):
        print(json.dumps({str(a): m.as_dict() for a, m in metrics.items()}))


FORMAT_HELP = (
    "kitti: 12 numbers a line, line N is frame N; kitti-indexed: the frame index, then the 12 numbers; "
    "tum: timestamp tx ty tz qx qy qz qw"
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dfvo", description="DF-VO monocular visual odometry")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="track a sequence offline and write its trajectory")
    r.add_argument("source", help="KITTI / TUM / EuRoC folder, image folder or video file")
    r.add_argument("--out", required=True, help="trajectory file to write")
    r.add_argument("--format", choices=[f.value for f in TrajectoryFormat], default="kitti", help=FORMAT_HELP)
    r.add_argument(
        "--depth", choices=["model", "auto", "stereo", "files", "none"], default="model",
        help="model: the model set's depth network (default); auto: stereo or sensor depth when the dataset has it",
    )  # fmt: skip
    r.add_argument(
        "--flow", choices=["model", "dis", "dis-fine", "dis-fast"], default=None,
        help="default: the model set's flow (DIS medium for the default set); DIS presets medium, fine, fast",
    )  # fmt: skip
    r.add_argument("--model-set", default="default", help="named depth + flow models (see `dfvo models list`)")
    r.add_argument("--model-dir", default=os.environ.get("DFVO_MODEL_DIR"),
                   help="folder of extra model sets, one sub-folder each (default: $DFVO_MODEL_DIR)")
    r.add_argument("--config", help="TOML or JSON file overriding any part of the configuration")
    r.add_argument("--intrinsics", type=_intrinsics, help="fx,fy,cx,cy[,k1,k2,p1,p2,k3] at the native image size")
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
        choices=["exact", "fast", "auto"],
        default="exact",
        help="exact: FP32 (OpenVINO on CPU when installed, else ONNX Runtime; DFVO_EXACT_ENGINE picks); "
        "fast: BF16 OpenVINO where the CPU has it; auto: fast if possible",
    )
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

    b = sub.add_parser("bench", help="benchmarks")
    bsub = b.add_subparsers(dest="bench", required=True)
    bg = bsub.add_parser("geometry", help="per-frame geometry time, ours vs. reference-style, same run")
    bg.add_argument("--frames", type=int, default=60, help="synthetic frames to track")
    bg.add_argument("--noise-px", type=float, default=0.1, help="Gaussian noise added to the exact flow, pixels")
    bg.add_argument("--json", action="store_true", help="print the report as JSON")
    bg.set_defaults(func=cmd_bench_geometry)

    x = sub.add_parser("export-models", help="convert DF-VO checkpoints to ONNX files with the model contract")
    x.add_argument("--flow", help="LiteFlowNet checkpoint (network-default.pytorch)")
    x.add_argument("--depth", help="monodepth2 folder (encoder.pth, depth.pth)")
    x.add_argument("--out", required=True, help="folder for the ONNX files")
    x.add_argument("--resolutions", default="640x192,1248x384", help="flow network sizes, WxH,…")
    x.add_argument("--depth-multiplier", type=float, default=5.4, help="DF-VO: 5.4 for stereo-trained KITTI models")
    x.set_defaults(func=cmd_export_models)

    m = sub.add_parser("models", help="model utilities")
    msub = m.add_subparsers(dest="models", required=True)
    mv = msub.add_parser("verify-reference", help="parity of the PyTorch definitions with the reference vectors")
    mv.add_argument("folder", help="the reference vectors (../shared/models/reference-vectors)")
    mv.add_argument("--json", action="store_true", help="print the report as JSON")
    mv.set_defaults(func=cmd_verify_reference)
    ml = msub.add_parser("list", help="the named model sets (built in, and from --model-dir / $DFVO_MODEL_DIR)")
    ml.add_argument("--model-dir", default=os.environ.get("DFVO_MODEL_DIR"),
                    help="folder of extra model sets (default: $DFVO_MODEL_DIR)")  # fmt: skip
    ml.set_defaults(func=cmd_models_list)

    mc = msub.add_parser("reference-checkpoints", help="write the reference random states as DF-VO checkpoints")
    mc.add_argument("folder", help="the reference vectors (../shared/models/reference-vectors)")
    mc.add_argument("--out", required=True, help="folder for network-default.pytorch and encoder.pth/depth.pth")
    mc.set_defaults(func=cmd_reference_checkpoints)

    bs = bsub.add_parser("service", help="service vs in-process pipeline: trajectories, overhead, restart, memory")
    bs.add_argument("source", help="a sequence (KITTI with stereo for metric depth)")
    bs.add_argument("--kill-after", type=int, default=25, help="kill the service after this frame and resume")
    bs.add_argument("--encoding", choices=["png", "jpeg"], default="png",
                    help="send the dataset's PNG files, or JPEG (quality 95) re-encodings of them")  # fmt: skip
    bs.add_argument("--json", action="store_true", help="print the report as JSON")
    bs.set_defaults(func=cmd_bench_service)
    bl = bsub.add_parser("load", help="concurrent sessions through the service vs the inference pool alone")
    bl.add_argument("source", help="a sequence to stream (e.g. ../shared/data/kitti/06_f0000-0050)")
    bl.add_argument("--sessions", type=int, default=4, help="sessions streaming at once")
    bl.add_argument("--frames", type=int, default=8, help="frames per session")
    bl.add_argument("--workers", type=int, default=2, help="inference worker processes")
    bl.add_argument("--model-dir", help="model sets folder (default: the DF-VO networks, random weights)")
    bl.add_argument("--model-set", default="dfvo-random", help="the model set the sessions use")
    bl.add_argument("--json", action="store_true", help="print the report as JSON")
    bl.set_defaults(func=cmd_bench_load)

    bm = bsub.add_parser("models", help="flow EPE, depth abs-rel and ms per frame: default models and DIS")
    bm.add_argument("--data", default="../shared/data", help="the shared datasets folder")
    bm.add_argument("--model-set", default="default", help="the model set whose depth network to measure")
    bm.add_argument("--flow-set", default="dfvo-s", help="a set whose flow network to measure beside DIS")
    bm.add_argument("--model-dir", default=os.environ.get("DFVO_MODEL_DIR"),
                    help="folder of extra model sets (default: $DFVO_MODEL_DIR)")
    bm.add_argument("--repeats", type=int, default=10, help="timed runs per measurement (the median is reported)")
    bm.add_argument("--json", action="store_true", help="print the report as JSON")
    bm.set_defaults(func=cmd_bench_models)

    tr = sub.add_parser("train", help="train the project's own depth or flow network (needs the torch extra)")
    tr.add_argument("network", choices=["depth", "flow"], help="which network's recipe to run")
    tr.add_argument("--shared", default="../shared", help="folder holding data/ (read in place)")
    tr.add_argument("--out", required=True, help="folder for the state dict, training journal and ONNX file")
    tr.add_argument("--steps", type=int, help="default: the shipped recipe's (depth 1000, flow 2400)")
    tr.add_argument("--seed", type=int, default=0, help="random seed (the recipes are seed-stable)")
    tr.add_argument("--threads", type=int, default=2, help="PyTorch intra-op threads")
    tr.set_defaults(func=cmd_train)

    bi = bsub.add_parser("inference", help="ms per frame of depth + flow: exact, fast and PyTorch eager, same run")
    bi.add_argument("--resolutions", default="640x192", help="flow network sizes WxH,… (e.g. 640x192,1248x384)")
    bi.add_argument("--frames", type=int, default=6, help="timed frames per path (the median is reported)")
    bi.add_argument("--depth-model", help="ONNX depth model (default: DF-VO architecture, random weights)")
    bi.add_argument("--flow-model", help="ONNX flow model (default: DF-VO architecture, random weights)")
    bi.add_argument("--threads", type=int, help="intra-op threads (default: all cores)")
    bi.add_argument("--json", action="store_true", help="print the report as JSON")
    bi.set_defaults(func=cmd_bench_inference)

    st = sub.add_parser("stream", help="stream a sequence to a running service and write the trajectory")
    st.add_argument("source", help="KITTI / TUM / EuRoC folder, image folder or video file")
    st.add_argument("--url", default="http://127.0.0.1:8000", help="the service's base URL")
    st.add_argument("--out", required=True, help="trajectory file to write (from the service's answers)")
    st.add_argument("--format", choices=[f.value for f in TrajectoryFormat], default="kitti", help=FORMAT_HELP)
    st.add_argument("--transport", choices=["ws", "http"], default="ws",
                    help="ws: one WebSocket stream; http: one POST per frame (keep-alive)")
    st.add_argument("--depth", choices=["model", "auto", "stereo", "files", "none"], default="model",
                    help="model: the model set's depth network; auto: stereo or sensor depth when the dataset has it")
    st.add_argument("--flow", choices=["model", "dis", "dis-fine", "dis-fast"], default="model",
                    help="model: the model set's flow (DIS medium for the default set); DIS presets medium, fine, fast")
    st.add_argument("--model-set", default="default", help="a model set the service offers (GET /models)")
    st.add_argument("--intrinsics", type=_intrinsics, help="fx,fy,cx,cy[,k1,k2,p1,p2,k3] at the native image size")
    st.add_argument("--api-key", help="sent as a Bearer token when the service requires keys (DFVO_API_KEYS)")
    st.add_argument("--quiet", action="store_true", help="no progress bar")
    st.set_defaults(func=cmd_stream)

    sv = sub.add_parser("serve", help="run the HTTP service (configured by DFVO_* environment variables)")
    sv.add_argument("--host", default="127.0.0.1", help="address to listen on (0.0.0.0: every interface)")
    sv.add_argument("--port", type=int, default=8000, help="TCP port")
    sv.set_defaults(func=cmd_serve)
    oa = sub.add_parser("openapi", help="write the service's OpenAPI document")
    oa.add_argument("--out", default="openapi.json", help="file to write")
    oa.set_defaults(func=cmd_openapi)

    d = sub.add_parser("demo", help="render a synthetic stereo sequence and track it (the main job)")
    d.add_argument("--out", default="runs/demo", help="folder for the rendered sequence, trajectory and plot")
    d.add_argument("--frames", type=int, default=60, help="frames to render and track")
    d.add_argument("--offline", action="store_true", help="track in-process instead of through the service")
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    d.set_defaults(
        func=cmd_demo,
        depth="stereo",
        flow="dis",
        config=None,
        gt_scale=None,
        gt=None,
        plot_align="none",
        json=False,
        format="kitti",
        depth_model=None,
        flow_model=None,
        model_set="default",
        model_dir=None,
        precision="exact",
        workers=0,
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except UnknownModelSetError as exc:
        print(f"dfvo: error: {exc}", file=sys.stderr)
        return 2
    except DfvoError as exc:
        print(f"dfvo: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
