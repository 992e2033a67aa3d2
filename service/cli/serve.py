"""``dfvo serve``, ``dfvo openapi``, ``dfvo stream`` and ``dfvo demo``: the service and its clients."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dfvo_core.evaluation import Alignment, aligned_positions, evaluate_odometry
from service.cli.common import (
    DEPTH_CHOICES,
    DEPTH_HELP,
    FLOW_CHOICES,
    FLOW_HELP,
    FORMAT_HELP,
    depth_kind,
    format_metrics,
    intrinsics_arg,
    progress_bar,
)
from service.cli.run import track_and_report
from service.io.datasets import Sequence
from service.io.trajectory import TrajectoryFormat, format_pose_line

if TYPE_CHECKING:
    from service.api.protocol import StreamMessage


def _messages(seq: Sequence, depth: str) -> Iterator[StreamMessage]:
    """Frames of a dataset as protocol messages: the files' own bytes (no re-encoding); video frames as PNG."""
    import cv2

    from service.api.protocol import StreamMessage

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
    from service.io.datasets import open_sequence

    seq = open_sequence(args.source, args.intrinsics)
    answers = _stream(seq, args)
    _report_answers(seq, args, answers, f"dfvo stream {seq.name} (depth {args.depth}, flow {args.flow})")
    return 0 if all("error" not in r for r in answers) else 1


def _stream(seq: Sequence, args: argparse.Namespace) -> list[dict[str, Any]]:
    """Create a session for ``seq`` on the service at ``args.url``, stream every frame, write the poses."""

    from models.recipe import DepthKind
    from service.api.schemas import CameraIn
    from service.client import DfvoClient
    from service.runner import resolve_depth

    depth = depth_kind(args.depth)
    mode = DepthKind.MODEL if depth == DepthKind.MODEL else resolve_depth(seq, depth)
    cam = seq.camera
    body: dict[str, object] = {
        "camera": CameraIn.of(cam).model_dump(), "depth": mode, "flow": args.flow, "model_set": args.model_set,
    }  # fmt: skip
    if mode == "stereo":
        body["stereo_baseline_m"] = seq.baseline_m
    if mode == "image":
        body["depth_scale"] = seq.depth_scale
    if args.map is not None:  # else the service decides by the depth (on for depth images)
        body["tracker"] = {"map": {"enabled": args.map}}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    answers: list[dict[str, Any]] = []
    with DfvoClient(args.url, api_key=args.api_key) as client:
        sid = client.create_session(body)
        if seq.ground_truth:  # for the viewer, beside the estimate (frame index first, then the 12 numbers)
            text = "".join(f"{k} " + " ".join(f"{v:.12e}" for v in T[:3].ravel()) + "\n"
                           for k, T in sorted(seq.ground_truth.items()))  # fmt: skip
            client.http.put(f"/sessions/{sid}/ground_truth", content=text).raise_for_status()
        print(f"dfvo stream: {seq.kind} '{seq.name}' → {args.url} session {sid} ({args.transport}, depth {mode})\n"
              f"  watch it live: {args.url.rstrip('/')}/sessions/{sid}/view", file=sys.stderr)  # fmt: skip
        messages = _messages(seq, mode)
        results = (
            client.stream(sid, messages) if args.transport == "ws" else (client.post_frame(sid, m) for m in messages)
        )
        with (
            out.open("w") as fh,
            progress_bar(len(seq), args.quiet) as bar,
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
        if keyframes := sum(1 for r in good if r.get("keyframe")):
            print(f"  local map: {keyframes} keyframes (GET /sessions/{sid}/trajectory?kind=refined: the adjusted one)")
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

    from service.api.app import create_app

    _limit_malloc_arenas()

    print(f"dfvo serve: the API on http://{args.host}:{args.port} (docs /docs, live viewer /view)", file=sys.stderr)
    # per-message deflate would spend ~10 ms per frame compressing already-compressed PNG/JPEG bytes
    uvicorn.run(create_app(), host=args.host, port=args.port, log_level="info", ws_per_message_deflate=False)
    return 0


def cmd_openapi(args: argparse.Namespace) -> int:
    from service.api.app import create_app
    from service.api.settings import Settings
    from service.api.store import MemoryStore

    doc = create_app(Settings(), MemoryStore()).openapi()
    Path(args.out).write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    print(f"  wrote {args.out} ({len(doc['paths'])} paths)")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """The main job: render the demo drive, bring the service up, stream it through, report accuracy."""
    from service.demo import local_service, render_demo_sequence
    from service.io.datasets import open_sequence

    root = Path(args.out)
    print(f"dfvo demo: rendering a {args.frames}-frame synthetic stereo drive into {root / 'sequence'}",
          file=sys.stderr)  # fmt: skip
    seq = open_sequence(render_demo_sequence(root / "sequence", args.frames))
    args.out = str(root / "trajectory.txt")
    if args.offline:
        return track_and_report(seq, args)

    with local_service() as (url, store):
        print(f"  service up at {url} (store: {store}); streaming over the WebSocket", file=sys.stderr)
        args.url, args.transport, args.api_key = url, "ws", None
        answers = _stream(seq, args)
        _report_answers(seq, args, answers, "dfvo demo through the service (stereo depth, DIS flow)")
        if args.keep:
            print(f"  the service stays up for the viewer: {url}/view (Ctrl-C to stop)", file=sys.stderr)
            with contextlib.suppress(KeyboardInterrupt):
                threading.Event().wait()
    return 0


def _report_answers(seq: Sequence, args: argparse.Namespace, answers: list[dict[str, Any]], title: str) -> None:
    """Methods, accuracy against the sequence's ground truth (when it has one) and a plot of what a
    service answered, keyed by the frame indices it answered for."""
    from service.io.plots import plot_trajectory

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
        print(format_metrics(m))
    est_xyz, gt_xyz = aligned_positions(gt, pred, Alignment.NONE)
    plot = plot_trajectory(plot_path, est_xyz, gt_xyz, title, f"ATE (none) {metrics[Alignment.NONE].ate:.3f} m")
    print(f"  trajectory → {args.out}; plot → {plot}")
    if getattr(args, "json", False):
        print(json.dumps({str(a): m.as_dict() for a, m in metrics.items()}))


def add_commands(sub: Any) -> None:
    """Register this family's subcommands on the top-level subparsers."""
    st = sub.add_parser("stream", help="stream a sequence to a running service and write the trajectory")
    st.add_argument("source", help="KITTI / TUM / EuRoC folder, image folder or video file")
    st.add_argument("--url", default="http://127.0.0.1:8000", help="the service's base URL")
    st.add_argument("--out", required=True, help="trajectory file to write (from the service's answers)")
    st.add_argument("--format", choices=[f.value for f in TrajectoryFormat], default="kitti", help=FORMAT_HELP)
    st.add_argument("--transport", choices=["ws", "http"], default="ws",
                    help="ws: one WebSocket stream; http: one POST per frame (keep-alive)")
    st.add_argument("--depth", choices=DEPTH_CHOICES, default="model", help=DEPTH_HELP)
    st.add_argument("--flow", choices=FLOW_CHOICES, default="model", help=FLOW_HELP)
    st.add_argument("--model-set", default="default", help="a model set the service offers (GET /models)")
    st.add_argument("--intrinsics", type=intrinsics_arg, help="fx,fy,cx,cy[,k1,k2,p1,p2,k3] at the native image size")
    st.add_argument("--map", action=argparse.BooleanOptionalAction, default=None,
                    help="keep the local map or not (default: the service decides by the depth, on for depth images)")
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
    d.add_argument("--keep", action="store_true", help="keep the service up afterwards, for its viewer (Ctrl-C)")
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
        map=None,
    )
