"""``dfvo bench service``: the service against the in-process pipeline on one sequence, in one run.

Starts ``dfvo serve`` as a real process (a private ``redis-server``, or ``DFVO_REDIS_URL``), then:
* tracks the sequence in-process (the reference trajectory and per-frame pipeline time);
* sends the dataset's PNG files as they are, or (``--encoding jpeg``) JPEG re-encodings, what camera
  streams send, which the in-process run then tracks too;
* streams it over the WebSocket and over POST: max position difference to the reference, and the
  service overhead per frame (p50 of client-observed latency minus the wall time of the pipeline call
  the service reports for that frame: decode, HTTP/WebSocket, Redis reads and the commit), with the
  decode time;
* streams it again, kills the service (SIGKILL) after frame ``kill_after``, restarts it, streams the
  rest: the resumed trajectory against the uninterrupted one;
* throughput of one WebSocket stream with two frames in flight (with ``DFVO_WORKERS`` > 0 the next
  frame's inference overlaps the current frame's geometry);
* memory: the service's resident set, and per session the Redis bytes of the state (and of the local
  map's kept keyframe images beside it) and per frame; the checkpoint's bytes a frame in-process;
* the decode floor: one frame's first image decoded on one thread here, as the service decodes it (the
  pipeline cannot start before it, so no service design takes that much off the overhead).
"""

from __future__ import annotations

import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from dfvo_core import DfvoConfig, Frame, OdometryState
from models.recipe import DepthKind, FlowKind, SourceRecipe, config_for
from service.api.commit import kept_change
from service.api.decode import decode_image
from service.api.protocol import StreamMessage
from service.api.schemas import CameraIn
from service.api.store.redis_keys import key
from service.bench.local_redis import LocalRedis, free_port
from service.client import DfvoClient
from service.io.datasets import Sequence, open_sequence
from service.runner import build_odometry

__all__ = ["bench_service", "bench_store", "start_service"]


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def start_service(port: int, redis_url: str | None,
                  settings: dict[str, str] | None = None) -> subprocess.Popen[bytes]:  # fmt: skip
    """``dfvo serve`` as a real process on ``port`` (extra ``DFVO_*`` ``settings``); returns once
    ``/readyz`` answers 200."""
    env = dict(os.environ) | (settings or {})
    env.pop("DFVO_REDIS_URL", None)
    if redis_url:
        env["DFVO_REDIS_URL"] = redis_url
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--port", str(port)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.time() + 60
    while time.time() < deadline:
        try:
            with DfvoClient(f"http://127.0.0.1:{port}") as c:
                if c.http.get("/readyz").status_code == 200:
                    return proc
        except Exception:
            time.sleep(0.2)
    proc.kill()
    raise RuntimeError("the service did not start")


@contextmanager
def bench_store() -> Iterator[tuple[str | None, int]]:
    """(Redis URL, free loopback port for the service): ``DFVO_REDIS_URL`` when set (used as it is,
    never flushed: sessions have their own keys), else a private ``redis-server`` started for the run
    and stopped after it, else None (the in-process store)."""
    port = free_port()
    url = os.environ.get("DFVO_REDIS_URL")
    binary = shutil.which("redis-server")
    if url or binary is None:
        yield url, port
        return
    with tempfile.TemporaryDirectory() as folder:
        server = LocalRedis(binary, Path(folder))
        server.start()
        try:
            yield server.url, port
        finally:
            server.stop()


def _as_jpeg(frames: list[Frame]) -> tuple[list[Frame], list[tuple[bytes, bytes | None]]]:
    """The bytes a client sends per frame and the frames the service decodes from them: JPEG (quality
    95, what camera streams send) is re-encoded here and the in-process run tracks the decoded JPEG too,
    so both sides see the same pixels."""
    sent: list[tuple[bytes, bytes | None]] = []
    seen: list[Frame] = []
    for f in frames:
        views = [f.image] + ([f.right_image] if f.right_image is not None else [])
        data = [cv2.imencode(".jpg", v, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes() for v in views]
        decoded = [np.asarray(cv2.imdecode(np.frombuffer(d, np.uint8), cv2.IMREAD_UNCHANGED)) for d in data]
        sent.append((data[0], data[1] if len(data) > 1 else None))
        seen.append(replace(f, image=decoded[0], right_image=decoded[1] if len(decoded) > 1 else None))
    return seen, sent


def _decode_floor_ms(images: list[bytes]) -> float:
    """p50 over the frames of decoding one image on one thread, what the service does with it."""
    times = []
    for data in images:
        start = time.perf_counter()
        decode_image(data, "image", 1 << 30)
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def bench_service(source: str, kill_after: int = 25, encoding: str = "png",
                  map_enabled: bool | None = None) -> dict[str, Any]:  # fmt: skip
    """``encoding``: ``png`` sends the dataset's own files as they are; ``jpeg`` re-encodes them (the
    colour or left image; depth images always go as the dataset's PNG). ``map_enabled``: the local map on
    or off for both runs (None: as the service decides it by the depth, on for depth images)."""
    with bench_store() as (redis_url, port):
        return _bench_service(source, kill_after, encoding, redis_url, port, map_enabled)


def _depth_of(seq: Sequence) -> DepthKind:
    """Metric depth the sequence carries: stereo, else its depth images, else none (monocular)."""
    if seq.has_right and seq.baseline_m:
        return DepthKind.STEREO
    return DepthKind.IMAGE if seq.has_depth else DepthKind.NONE


def _bench_service(source: str, kill_after: int, encoding: str, redis_url: str | None, port: int,
                   map_enabled: bool | None) -> dict[str, Any]:  # fmt: skip
    seq = open_sequence(source)
    depth = _depth_of(seq)
    baseline = seq.baseline_m if depth is DepthKind.STEREO else None
    tracker = {} if map_enabled is None else {"map": {"enabled": map_enabled}}
    recipe = SourceRecipe(depth, FlowKind.DIS, stereo_baseline_m=baseline)
    config = DfvoConfig().merged(tracker)
    vo = build_odometry(seq, recipe, config)
    frames = list(seq.frames(right=depth is DepthKind.STEREO, depth=depth is DepthKind.IMAGE))
    sent: list[tuple[bytes, bytes | None]] | None = None
    if encoding == "jpeg":
        frames, sent = _as_jpeg(frames)
    elif encoding != "png":
        raise ValueError(f"encoding must be png or jpeg, not {encoding!r}")
    state, ref_xyz, pipeline_ms = OdometryState(), [], []
    # a frame's checkpoint: the whole state, its map's part, and what the service writes of it (the state
    # less the map's kept keyframe images, and those it kept this frame: each is written once)
    checkpoint_bytes, map_bytes, written = [], [], []
    for f in frames:
        start = time.perf_counter()
        before = state
        state, r = vo.process(state, f)
        pipeline_ms.append((time.perf_counter() - start) * 1e3)
        ref_xyz.append(r.T_w_cur[:3, 3])
        checkpoint_bytes.append(len(state.to_bytes()))
        map_bytes.append(r.map_bytes)
        change = kept_change(before, state)
        added = sum(map(len, change.add.values())) if change is not None else 0
        written.append(len(state.to_bytes(kept_apart=True)) + added)
    ref = np.array(ref_xyz)
    mode = str(depth)
    cam = seq.camera
    body: dict[str, Any] = {"camera": CameraIn.of(cam).model_dump(), "depth": mode}
    if mode == "stereo":
        body["stereo_baseline_m"] = seq.baseline_m
    if mode == "image":
        body["depth_scale"] = seq.depth_scale
    if tracker:
        body["tracker"] = tracker
    if sent is None:
        sent = [
            (s.image.read_bytes(), s.right_image.read_bytes() if mode == "stereo" and s.right_image else None)  # type: ignore[union-attr]
            for s in seq.specs
        ]
    depths = [s.depth.read_bytes() if mode == "image" and s.depth else None for s in seq.specs]
    messages = [
        StreamMessage(s.index, s.timestamp, left, right if mode == "stereo" else None, d)
        for s, (left, right), d in zip(seq.specs, sent, depths, strict=True)
    ]
    url = f"http://127.0.0.1:{port}"
    report: dict[str, Any] = {"source": source, "depth": mode, "map": config_for(recipe, config).map.on,
                              "encoding": encoding, "frames": len(frames),
                              "bytes_per_frame": statistics.median(len(m.image) + len(m.right or b"")
                                                                   + len(m.depth or b"") for m in messages),
                              "checkpoint_bytes_p50": statistics.median(checkpoint_bytes),
                              "map_bytes_p50": statistics.median(map_bytes),
                              "checkpoint_written_bytes_mean": statistics.mean(written),
                              "store": "redis" if redis_url else "memory",
                              "pipeline_ms_p50": statistics.median(pipeline_ms[1:]),
                              "decode_floor_ms_p50": _decode_floor_ms([left for left, _ in sent])}  # fmt: skip
    proc = start_service(port, redis_url)
    try:
        with DfvoClient(url) as c:
            for transport in ("ws", "http"):
                sid = c.create_session(body)
                latencies, xyz, answers = [], [], []
                if transport == "ws":
                    # one connection, one frame in flight: the time between answers is one round trip
                    start = time.perf_counter()
                    for answer in c.stream(sid, messages, window=1):
                        now = time.perf_counter()
                        latencies.append((now - start) * 1e3)
                        start = now
                        xyz.append(answer["pose"]["translation"])
                        answers.append(answer)
                else:
                    for msg in messages:
                        start = time.perf_counter()
                        answer = c.post_frame(sid, msg)
                        latencies.append((time.perf_counter() - start) * 1e3)
                        xyz.append(answer["pose"]["translation"])
                        answers.append(answer)
                served = [a["timings_ms"]["service_pipeline"] for a in answers]
                # per frame: what the client waited minus the pipeline's own wall time for that same frame
                # in the service (the two runs' pipeline times differ by machine noise of ±10 %)
                overhead = [lat - s for lat, s in zip(latencies[1:], served[1:], strict=True)]
                vs_offline = [lat - p for lat, p in zip(latencies[1:], pipeline_ms[1:], strict=True)]
                report[transport] = {
                    "max_position_diff_m": float(np.abs(np.array(xyz) - ref).max()),
                    "latency_ms_p50": statistics.median(latencies[1:]),
                    "overhead_ms_p50": statistics.median(overhead),
                    "latency_minus_offline_pipeline_ms_p50": statistics.median(vs_offline),
                    # where the overhead goes, measured inside the service
                    "service_admit_ms_p50": statistics.median(a["timings_ms"]["service_admit"] for a in answers[1:]),
                    "service_decode_ms_p50": statistics.median(a["timings_ms"]["service_decode"] for a in answers[1:]),
                    "service_state_load_ms_p50": statistics.median(
                        a["timings_ms"]["service_state_load"] for a in answers[1:]
                    ),
                    "service_pipeline_ms_p50": statistics.median(served[1:]),
                    "service_commit_ms_p50": statistics.median(a["timings_ms"]["service_commit"] for a in answers[1:]),
                    "service_record_ms_p50": statistics.median(a["timings_ms"]["service_record"] for a in answers[1:]),
                    # arrival → answer ready, less the pipeline; the rest of the overhead is the transport
                    "service_side_overhead_ms_p50": statistics.median(
                        a["timings_ms"]["service_overhead"] for a in answers[1:]
                    ),
                    "pipeline_stages_ms_p50": statistics.median(
                        sum(v for k, v in a["timings_ms"].items() if not k.startswith("service_")) for a in answers[1:]
                    ),
                }
            straight = c.create_session(body)
            start = time.perf_counter()
            straight_xyz = [a["pose"]["translation"] for a in c.stream(straight, messages, window=2)]
            report["ws_stream_fps"] = len(messages) / (time.perf_counter() - start)  # two frames in flight
            sid = c.create_session(body)
            first = [a["pose"]["translation"] for a in c.stream(sid, messages[: kill_after + 1])]
            report["service_rss_mb"] = _rss_mb(proc.pid)
            if redis_url:
                import redis

                rc = redis.Redis.from_url(redis_url)
                state_bytes = rc.memory_usage(key(sid, "state")) or 0
                traj_bytes = rc.memory_usage(key(sid, "traj")) or 0
                report["redis_state_bytes"] = int(state_bytes)
                report["redis_kept_bytes"] = int(rc.memory_usage(key(sid, "kept")) or 0)  # the map's kept images
                report["redis_bytes_per_frame"] = traj_bytes / (kill_after + 1)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        proc = start_service(port, redis_url)
        with DfvoClient(url) as c:
            resumed_from = c.session(sid)["last_frame_index"] if redis_url else None
            rest = [a["pose"]["translation"] for a in c.stream(sid, messages[kill_after + 1 :])] if redis_url else []
    finally:
        proc.terminate()
        proc.wait(10)
    if redis_url:
        diff = float(np.abs(np.array(first + rest) - np.array(straight_xyz)).max())
        report["kill_restart"] = {"killed_after_frame": kill_after, "resumed_from": (resumed_from or 0) + 1,
                                  "max_position_diff_vs_uninterrupted_m": diff}  # fmt: skip
    else:
        report["kill_restart"] = "skipped: no Redis server (the in-process store does not survive a restart)"
    return report
