"""``dfvo bench load``: concurrent sessions on loopback against the inference pool's own throughput.

1. The pool alone: ``workers`` inference processes with the chosen model set, fed by as many streams
   as there will be sessions, kept full; frames per second is the inference-bound throughput, measured
   before and after (2) and averaged (the machine's speed drifts).
2. The service (``dfvo serve`` with ``DFVO_WORKERS`` set, a private Redis): ``sessions``
   WebSocket clients stream the same frames at once; frames per second over all sessions from the
   moment every session's first frame is answered (a session's start, depth only, is left out as the
   pool's warm-up is), and that as a fraction of (1). Where the cores went: CPU per frame of the
   service process and of its workers, against the pool's workers alone.
3. Memory during (2), sampled: the resident set of the service and its worker processes together,
   the service process's growth per session, and Redis bytes per session (state) and per frame.

Without a model set the DF-VO architectures with random weights are exported at 640×192 (the
``torch`` extra), so the figures hold for the published networks' cost.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import threading
import time
from collections import deque
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import numpy as np

from models.registry import resolve_model_set
from service.api.protocol import StreamMessage
from service.api.schemas import CameraIn
from service.api.store.redis_keys import key
from service.bench.service import bench_store, start_service
from service.client import DfvoClient
from service.io.datasets import open_sequence

__all__ = ["bench_load", "marginal_stream_bytes"]


def _descendants(pid: int) -> list[int]:
    """Children of every thread of ``pid`` (a pool started from a request thread is that thread's
    child, not the main thread's), recursively."""
    out: list[int] = []
    for children in Path(f"/proc/{pid}/task").glob("*/children"):
        try:
            kids = [int(c) for c in children.read_text().split()]
        except OSError:
            continue
        for kid in kids:
            out += [kid, *_descendants(kid)]
    return out


def _tree_rss_mb(pid: int) -> float:
    """Resident set of a process and all its descendants, MB."""
    return sum(_rss_mb(p) for p in {pid, *_descendants(pid)})


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system, all threads) a process has used."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def _random_dfvo_set(folder: Path) -> Path:
    """The DF-VO networks with random weights as a model set ``dfvo-random`` under ``folder``."""
    import torch

    from models.export.liteflownet import LiteFlowNet
    from models.export.monodepth2 import Monodepth2
    from models.export.onnx_export import export_depth, export_flow

    torch.manual_seed(0)
    target = folder / "dfvo-random"
    export_depth(Monodepth2().eval(), target, 640, 192, 5.4, "random weights (benchmark)", {})
    export_flow(LiteFlowNet().eval(), target, 640, 192, "random weights (benchmark)", {})
    return folder


def _pool_throughput(model_dir: Path, set_name: str, seq_frames: list[Any], camera: Any, workers: int,
                     streams: int, frames_per_stream: int) -> tuple[float, float]:  # fmt: skip
    """(frames per second, the workers' CPU ms per frame)."""
    from dfvo_core.frames import FramePreparer
    from models.pool import InferencePool
    from models.recipe import DepthKind, FlowKind, SourceRecipe

    ms = resolve_model_set(set_name, model_dir)
    spec = SourceRecipe.resolve(DepthKind.MODEL if ms.depth else DepthKind.NONE, FlowKind.MODEL, ms)
    prep = FramePreparer(camera, (640, 192))
    prepared = [prep.prepare(f) for f in seq_frames[: frames_per_stream + 1]]
    pool = InferencePool(spec, workers=workers, max_pending=4 * streams)
    try:
        # warm-up: one frame per stream (first runs allocate)
        for s in range(streams):
            pool.infer(f"s{s}", prepared[1], prepared[0].image_work, timeout_s=300)
        # kept full, as the service's clients keep it (two frames in flight per stream, no barrier
        # between rounds: a round's slowest frame would leave workers idle)
        cpu_before = sum(_cpu_s(p) for p in pool.worker_pids)
        start = time.perf_counter()
        jobs = deque((f"s{s}", k) for k in range(1, frames_per_stream + 1) for s in range(streams))
        in_flight: deque[Future[Any]] = deque()
        while jobs or in_flight:
            while jobs and len(in_flight) < 2 * streams:
                stream, k = jobs.popleft()
                in_flight.append(pool.submit(stream, prepared[k], prepared[k - 1].image_work))
            in_flight.popleft().result(timeout=300)
        elapsed = time.perf_counter() - start
        cpu_ms = 1e3 * (sum(_cpu_s(p) for p in pool.worker_pids) - cpu_before) / (streams * frames_per_stream)
        return streams * frames_per_stream / elapsed, cpu_ms
    finally:
        pool.close()


def marginal_stream_bytes(rc: Any, key: str, n: int = 500) -> float:
    """Redis bytes per trajectory entry without the stream's fixed cost and allocation rounding: a probe
    stream of ``n`` of the session's own records (repeated) against one of a single record."""
    entries = rc.xrange(key)
    if not entries:
        return float("nan")
    probe = f"{key}:probe"
    rc.delete(probe)
    rc.xadd(probe, entries[0][1])
    one = rc.memory_usage(probe, samples=0) or 0
    pipe = rc.pipeline(transaction=False)
    for i in range(1, n):
        pipe.xadd(probe, entries[i % len(entries)][1])
    pipe.execute()
    many = rc.memory_usage(probe, samples=0) or 0
    rc.delete(probe)
    return float((many - one) / (n - 1))


def bench_load(source: str, sessions: int = 4, frames: int = 8, workers: int = 2,
               model_dir: Path | None = None, model_set: str = "dfvo-random",
               in_thread: bool = False) -> dict[str, Any]:  # fmt: skip
    """``in_thread``: also stream the same sessions through a service with ``DFVO_WORKERS=0`` (depth and
    flow in its request threads), between the pooled run and the pool's second measurement."""
    seq = open_sequence(source)
    specs = seq.specs[: frames + 1]
    messages = [StreamMessage(s.index, s.timestamp, s.image.read_bytes()) for s in specs]  # type: ignore[union-attr]
    seq_frames = [seq.frame(s) for s in specs]
    with tempfile.TemporaryDirectory() as tmp:
        if model_dir is None:
            model_dir = _random_dfvo_set(Path(tmp))
        report: dict[str, Any] = {"source": source, "sessions": sessions, "frames_per_session": frames,
                                  "workers": workers, "model_set": model_set}  # fmt: skip
        def pool_fps() -> tuple[float, float]:
            return _pool_throughput(model_dir, model_set, seq_frames, seq.camera, workers, sessions, frames)

        # the pool alone before and after the service run: this machine's speed drifts by tens of
        # per cent within minutes, so the service is compared with the mean of the two
        before = pool_fps()
        report |= _service_load(model_dir, model_set, seq, messages, sessions, workers)
        if in_thread:
            alone = _service_load(model_dir, model_set, seq, messages, sessions, 0)
            report["in_thread"] = {k: alone[k] for k in ("service_fps", "service_process_cpu_ms_per_frame",
                                                        "rss_peak_mb_service_and_workers", "errors")}  # fmt: skip
            report["pooled_over_in_thread"] = report["service_fps"] / alone["service_fps"]
        after = pool_fps()
    report["pool_fps_before_after"] = [before[0], after[0]]
    report["pool_workers_cpu_ms_per_frame"] = (before[1] + after[1]) / 2
    report["pool_fps"] = (before[0] + after[0]) / 2
    report["service_fraction_of_pool"] = report["service_fps"] / report["pool_fps"]
    return report


def _service_load(model_dir: Path, model_set: str, seq: Any, messages: list[StreamMessage], sessions: int,
                  workers: int) -> dict[str, Any]:  # fmt: skip
    with bench_store() as (redis_url, port):
        return _service_load_on(model_dir, model_set, seq, messages, sessions, workers, redis_url, port)


def _service_load_on(model_dir: Path, model_set: str, seq: Any, messages: list[StreamMessage], sessions: int,
                     workers: int, redis_url: str | None, port: int) -> dict[str, Any]:  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    proc = start_service(port, redis_url, {"DFVO_WORKERS": str(workers), "DFVO_MODEL_DIR": str(model_dir),
                                           "DFVO_WORKER_QUEUE": str(4 * sessions)})  # fmt: skip
    cam = seq.camera
    body = {"camera": CameraIn.of(cam).model_dump(), "model_set": model_set, "depth": "model", "flow": "model"}
    out: dict[str, Any] = {"store": "redis" if redis_url else "memory"}
    try:
        with DfvoClient(url) as c:
            # warm-up session: loads the workers' models and the first-run allocations, then goes away
            warm = c.create_session(body)
            list(c.stream(warm, messages[:2]))
            c.http.delete(f"/sessions/{warm}")
            time.sleep(0.5)
            main_before = _rss_mb(proc.pid)
            ids = [c.create_session(body) for _ in range(sessions)]
        samples: list[float] = []
        stop = threading.Event()

        def sample() -> None:
            while not stop.is_set():
                samples.append(_tree_rss_mb(proc.pid))
                time.sleep(0.2)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        errors: list[str] = []
        counts = [0] * sessions
        # a session's first frame is a start-up cost (depth only, no flow), as the pool's warm-up is:
        # every session's first frame is answered before the clock starts
        started = threading.Barrier(sessions + 1, timeout=600)
        first_s = [0.0] * sessions

        def run(i: int) -> None:
            with DfvoClient(url) as client:
                t0 = time.perf_counter()
                first = list(client.stream(ids[i], messages[:1]))
                first_s[i] = time.perf_counter() - t0
                errors.extend(str(a) for a in first if "error" in a)
                started.wait()
                for answer in client.stream(ids[i], messages[1:], window=2):
                    if "error" in answer:
                        errors.append(str(answer))
                    else:
                        counts[i] += 1

        threads = [threading.Thread(target=run, args=(i,)) for i in range(sessions)]
        for t in threads:
            t.start()
        started.wait()
        workers_pids = _descendants(proc.pid)
        cpu_before = _cpu_s(proc.pid), sum(_cpu_s(p) for p in workers_pids)
        start = time.perf_counter()
        for t in threads:
            t.join()
        elapsed = time.perf_counter() - start
        cpu_after = _cpu_s(proc.pid), sum(_cpu_s(p) for p in workers_pids)
        main_after = _rss_mb(proc.pid)
        with DfvoClient(url) as c:
            out["cached_mb_per_session"] = float(
                np.mean([c.session(sid).get("cached_bytes", 0) for sid in ids]) / 1e6
            )
        stop.set()
        sampler.join()
        out["service_fps"] = sum(counts) / elapsed
        out["frames_answered"] = sum(counts)
        out["first_frame_s_p50"] = statistics.median(first_s)  # four at once: depth of each
        # where the two cores went: the service process (routes, decode, geometry, store) against
        # the inference workers, per answered frame
        out["service_process_cpu_ms_per_frame"] = 1e3 * (cpu_after[0] - cpu_before[0]) / max(sum(counts), 1)
        out["workers_cpu_ms_per_frame"] = 1e3 * (cpu_after[1] - cpu_before[1]) / max(sum(counts), 1)
        out["cpu_utilisation"] = (cpu_after[0] - cpu_before[0] + cpu_after[1] - cpu_before[1]) / (
            elapsed * (os.cpu_count() or 1)
        )
        out["errors"] = errors[:5]
        out["rss_peak_mb_service_and_workers"] = max(samples) if samples else None
        out["rss_median_mb_service_and_workers"] = statistics.median(samples) if samples else None
        out["service_process_growth_mb_per_session"] = (main_after - main_before) / sessions
        if redis_url:
            import redis

            rc = redis.Redis.from_url(redis_url)
            out["redis_state_bytes_per_session"] = float(
                np.mean([rc.memory_usage(key(sid, "state")) or 0 for sid in ids])
            )
            per_frame = [marginal_stream_bytes(rc, key(sid, "traj")) for sid in ids]
            out["redis_bytes_per_frame"] = float(np.mean(per_frame))
    finally:
        proc.terminate()
        proc.wait(30)
    return out
