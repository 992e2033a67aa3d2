"""``dfvo bench gateway``: what nginx in front of two replicas adds to a frame, measured in one run.

The deployment's topology without Docker: a private Redis, two ``dfvo serve`` processes and Debian's nginx
running the shipped ``docker/nginx.conf`` (upstreams and listen address swapped for loopback ports). The
same frames go, one at a time, straight to a replica and through the gateway, alternating between the two
paths frame by frame so that the machine's drift hits both; per frame, the overhead is what the client
waited less the pipeline's own wall time in the service (``service_pipeline``), and the gateway's share is
the difference of the two paths' overheads.
"""

from __future__ import annotations

import itertools
import os
import re
import shutil
import statistics
import subprocess
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from numpy.typing import NDArray

from dfvo_core import DfvoConfig, OdometryState
from models.recipe import DepthKind, FlowKind, SourceRecipe
from service.api.protocol import StreamMessage
from service.api.schemas import CameraIn
from service.bench.local_redis import LocalRedis, free_port
from service.bench.service import start_service
from service.client import DfvoClient
from service.io.datasets import Sequence, open_sequence
from service.runner import build_odometry

__all__ = ["bench_gateway", "bench_gateway_load", "gateway_config", "in_process_positions", "nginx_binary",
           "session_body", "topology"]

NGINX_CONF = Path(__file__).resolve().parents[2] / "docker" / "nginx.conf"


def nginx_binary() -> str | None:
    return shutil.which("nginx") or next((p for p in ("/usr/sbin/nginx",) if Path(p).is_file()), None)


def gateway_config(upstream_ports: list[int], port: int, workdir: Path) -> Path:
    """``docker/nginx.conf`` with loopback upstreams and listen address; logs and temp files in ``workdir``."""
    if not NGINX_CONF.is_file():
        raise FileNotFoundError(f"{NGINX_CONF} (the gateway's configuration) is part of a checkout, not the package")
    text = NGINX_CONF.read_text()
    servers = "".join(f"\n    server 127.0.0.1:{p} max_fails=1 fail_timeout=10s;" for p in upstream_ports)
    text, n = re.subn(r"(upstream dfvo \{)(?:\n\s*server [^\n]+;)+", lambda m: m.group(1) + servers, text)
    if n != 1:
        raise ValueError(f"{NGINX_CONF} has no upstream block to point at the replicas")
    text, n = re.subn(r"listen 8080;", f"listen 127.0.0.1:{port};", text)
    if n != 1:
        raise ValueError(f"{NGINX_CONF} does not listen on 8080")
    text = text.replace("access_log /dev/stdout;", f"access_log {workdir}/access.log;")
    conf = workdir / "nginx.conf"
    conf.write_text(f"pid {workdir}/nginx.pid;\nerror_log {workdir}/error.log warn;\nuser root;\n" + text)
    return conf


@contextmanager
def topology(redis_binary: str, workdir: Path, replicas: int = 2) -> Iterator[tuple[str, list[str], list[Any]]]:
    """(gateway URL, the replicas' URLs, their processes): Redis, the replicas and nginx, stopped on exit."""
    nginx = nginx_binary()
    if nginx is None:
        raise RuntimeError("no nginx on this machine (apt-get install nginx)")
    redis = LocalRedis(redis_binary, workdir)
    redis.start()
    procs: list[subprocess.Popen[bytes]] = []
    gateway: subprocess.Popen[bytes] | None = None
    try:
        ports = [free_port() for _ in range(replicas)]
        for k, p in enumerate(ports):
            procs.append(start_service(p, redis.url, {"DFVO_REPLICA_ID": f"replica-{k + 1}", "DFVO_WORKERS": "0"}))
        port = free_port()
        conf = gateway_config(ports, port, workdir)
        gateway = subprocess.Popen([nginx, "-p", str(workdir), "-c", str(conf), "-g", "daemon off;"],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 20
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline or gateway.poll() is not None:
                log = (workdir / "error.log").read_text() if (workdir / "error.log").exists() else ""
                raise RuntimeError(f"nginx did not come up: {log[-2000:]}")
            time.sleep(0.1)
        yield url, [f"http://127.0.0.1:{p}" for p in ports], procs
    finally:
        if gateway is not None:
            gateway.terminate()
            gateway.wait(10)
        for proc in procs:
            if proc.poll() is None:
                proc.terminate()
                proc.wait(10)
        redis.stop()


def bench_gateway(source: str, frames: int | None = None) -> dict[str, Any]:
    binary = shutil.which("redis-server")
    if binary is None:
        raise RuntimeError("needs redis-server (the replicas share one)")
    seq = open_sequence(source)
    stereo, body = session_body(seq)
    specs = seq.specs[:frames] if frames else seq.specs
    messages = [
        StreamMessage(s.index, s.timestamp, _read(s.image) or b"", _read(s.right_image) if stereo else None)
        for s in specs
    ]
    latency: dict[str, list[float]] = {"gateway": [], "direct": []}
    overhead: dict[str, list[float]] = {"gateway": [], "direct": []}
    with (
        tempfile.TemporaryDirectory() as folder,
        topology(binary, Path(folder)) as (gw, direct, _),
        DfvoClient(gw) as via,
        DfvoClient(direct[0]) as straight,
    ):
        sessions = {"gateway": via.create_session(body), "direct": straight.create_session(body)}
        clients = {"gateway": via, "direct": straight}
        for k, msg in enumerate(messages):
            for path in ("gateway", "direct") if k % 2 == 0 else ("direct", "gateway"):
                start = time.perf_counter()
                answer = clients[path].post_frame(sessions[path], msg)
                ms = (time.perf_counter() - start) * 1e3
                if k:  # the first frame loads the session's sources
                    latency[path].append(ms)
                    overhead[path].append(ms - answer["timings_ms"]["service_pipeline"])
    added = [g - d for g, d in zip(overhead["gateway"], overhead["direct"], strict=True)]
    return {
        "source": source, "frames": len(messages), "depth": body["depth"], "replicas": 2,
        "latency_ms_p50": {p: statistics.median(v) for p, v in latency.items()},
        "overhead_ms_p50": {p: statistics.median(v) for p, v in overhead.items()},
        "gateway_added_ms_p50": statistics.median(added),
        "gateway_added_ms_p90": statistics.quantiles(added, n=10)[-1] if len(added) >= 10 else max(added),
    }


def session_body(seq: Sequence) -> tuple[bool, dict[str, Any]]:
    """(stereo?, the session's body): stereo depth where the sequence has right images, else none; DIS
    flow (what :func:`in_process_positions` tracks with)."""
    stereo = bool(seq.has_right and seq.baseline_m)
    body: dict[str, Any] = {"camera": CameraIn.of(seq.camera).model_dump(), "depth": "stereo" if stereo else "none",
                            "flow": "dis"}  # fmt: skip
    if stereo:
        body["stereo_baseline_m"] = seq.baseline_m
    return stereo, body


def _read(path: Path | None) -> bytes | None:
    return None if path is None else path.read_bytes()


def bench_gateway_load(source: str, sessions: int = 64, frames: int = 10) -> dict[str, Any]:
    """``sessions`` clients streaming at once through the gateway, each the first ``frames`` frames, one at a
    time, waiting as long as a 429 or 503 answer's ``Retry-After`` says: the answers by status, whether
    every refusal carried Retry-After, each session's frames per second (its first answer to its last),
    the topology's resident memory at its peak, and whether every trajectory equals the in-process one."""
    binary = shutil.which("redis-server")
    if binary is None:
        raise RuntimeError("needs redis-server (the replicas share one)")
    seq = open_sequence(source)
    stereo, body = session_body(seq)
    expected = in_process_positions(seq, frames)
    parts = [{"image": ("l.png", _read(s.image) or b"", "image/png"),
              **({"right": ("r.png", _read(s.right_image) or b"", "image/png")} if stereo else {})}
             for s in seq.specs[:frames]]  # fmt: skip
    statuses: Counter[int] = Counter()
    refusals_without_retry_after = 0
    guard = threading.Lock()

    def call(c: httpx.Client, method: str, path: str, **kw: Any) -> httpx.Response:
        nonlocal refusals_without_retry_after
        while True:
            r = c.request(method, path, **kw)
            with guard:
                statuses[r.status_code] += 1
            if r.status_code not in (429, 503):
                return r
            retry = r.headers.get("retry-after")
            if retry is None:
                with guard:
                    refusals_without_retry_after += 1
            time.sleep(min(float(retry or 1), 5.0))

    def session(url: str) -> tuple[list[list[float]], float]:
        with httpx.Client(base_url=url, timeout=300) as c:
            sid = call(c, "POST", "/sessions", json=body).json()["id"]
            xyz, stamps = [], []
            for k, files in enumerate(parts):
                r = call(c, "POST", f"/sessions/{sid}/frames", params={"frame_index": k}, files=files)
                r.raise_for_status()
                xyz.append(r.json()["pose"]["translation"])
                stamps.append(time.perf_counter())
            return xyz, (len(stamps) - 1) / max(stamps[-1] - stamps[0], 1e-9)

    with tempfile.TemporaryDirectory() as folder, topology(binary, Path(folder)) as (gw, _, _procs):
        peak = [0.0]
        done = threading.Event()

        def watch_memory() -> None:
            while not done.wait(0.5):
                # this process's children: the replicas, nginx (master and worker), Redis
                peak[0] = max(peak[0], _tree_rss_mb(os.getpid(), own=False))

        watcher = threading.Thread(target=watch_memory, daemon=True)
        watcher.start()
        start = time.perf_counter()
        with ThreadPoolExecutor(max_workers=sessions) as pool:
            results = list(pool.map(session, [gw] * sessions))
        wall_s = time.perf_counter() - start
        done.set()
        watcher.join()
    fps = [f for _, f in results]
    diff = max(float(np.abs(np.array(xyz) - np.array(expected)).max()) for xyz, _ in results)
    return {
        "source": source, "sessions": sessions, "frames_per_session": frames, "replicas": 2,
        "answers_by_status": dict(sorted(statuses.items())),
        "refusals_without_retry_after": refusals_without_retry_after,
        "wall_s": wall_s, "frames_per_s_total": sessions * frames / wall_s,
        "session_fps_min": min(fps), "session_fps_max": max(fps), "slowest_over_fastest": min(fps) / max(fps),
        "rss_peak_mb_replicas_gateway_redis": peak[0], "max_position_diff_vs_in_process_m": diff,
    }


def in_process_positions(seq: Sequence, frames: int | None = None) -> NDArray[np.float64]:
    """(N,3) camera positions of the first ``frames`` frames tracked in this process as the service tracks
    them (stereo depth where the sequence has it, else none; DIS flow): what ``dfvo run`` gives."""
    stereo = bool(seq.has_right and seq.baseline_m)
    recipe = SourceRecipe(DepthKind.STEREO if stereo else DepthKind.NONE, FlowKind.DIS,
                          stereo_baseline_m=seq.baseline_m if stereo else None)  # fmt: skip
    vo = build_odometry(seq, recipe, DfvoConfig())
    state, xyz = OdometryState(), []
    for frame in itertools.islice(seq.frames(right=stereo), frames):
        state, r = vo.process(state, frame)
        xyz.append(r.T_w_cur[:3, 3])
    return np.array(xyz)


def _tree_rss_mb(pid: int, own: bool = True) -> float:
    """Resident memory of a process (``own=False``: 0 for itself) and all its descendants, from /proc."""
    total = 0.0
    if own:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines() if Path(f"/proc/{pid}").exists() else []:
            if line.startswith("VmRSS:"):
                total += int(line.split()[1]) / 1024
    for task in Path(f"/proc/{pid}/task").glob("*") if Path(f"/proc/{pid}").exists() else []:
        children = (task / "children").read_text().split() if (task / "children").exists() else []
        total += sum(_tree_rss_mb(int(c)) for c in children)
    return total
