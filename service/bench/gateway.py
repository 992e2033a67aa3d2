"""``dfvo bench gateway``: what nginx in front of two replicas adds to a frame, measured in one run.

The deployment's topology without Docker: a private Redis, two ``dfvo serve`` processes and Debian's nginx
running the shipped ``docker/nginx.conf`` (upstreams and listen address swapped for loopback ports). The
same frames go, one at a time, straight to a replica and through the gateway, alternating between the two
paths frame by frame so that the machine's drift hits both; per frame, the overhead is what the client
waited less the pipeline's own wall time in the service (``service_pipeline``), and the gateway's share is
the difference of the two paths' overheads.
"""

from __future__ import annotations

import re
import shutil
import statistics
import subprocess
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx

from service.api.protocol import StreamMessage
from service.api.schemas import CameraIn
from service.bench.local_redis import LocalRedis, free_port
from service.bench.service import start_service
from service.client import DfvoClient
from service.io.datasets import open_sequence

__all__ = ["bench_gateway", "gateway_config", "nginx_binary", "topology"]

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
    stereo = bool(seq.has_right and seq.baseline_m)
    body: dict[str, Any] = {"camera": CameraIn.of(seq.camera).model_dump(), "depth": "stereo" if stereo else "none",
                            "flow": "dis"}  # fmt: skip
    if stereo:
        body["stereo_baseline_m"] = seq.baseline_m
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


def _read(path: Path | None) -> bytes | None:
    return None if path is None else path.read_bytes()
