"""The deployment's topology without Docker: Debian's nginx, with the shipped ``docker/nginx.conf``, in front
of two ``dfvo serve`` processes sharing a private Redis. Frames posted through the gateway alternate between
the replicas, a WebSocket stream goes through its upgrade, and a replica killed mid-stream leaves the stream
to the other; every trajectory equals the in-process one (what ``dfvo run`` computes)."""

from __future__ import annotations

import itertools
import re
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from dfvo_core import DfvoConfig, OdometryState
from models.recipe import DepthKind, FlowKind, SourceRecipe
from service.api.protocol import StreamMessage
from service.bench.local_redis import LocalRedis, free_port
from service.bench.service import start_service
from service.client import DfvoClient
from service.demo import DEMO_BASELINE_M, render_demo_sequence
from service.io.datasets import open_sequence
from service.runner import build_odometry
from tests.service.test_stream import BODY

ROOT = Path(__file__).resolve().parents[2]
NGINX = shutil.which("nginx") or next((p for p in ("/usr/sbin/nginx",) if Path(p).is_file()), None)
FRAMES, KILL_AFTER = 32, 25

pytestmark = [
    pytest.mark.redis,
    pytest.mark.skipif(NGINX is None, reason="no nginx on this machine (apt-get install nginx)"),
]


def gateway_config(upstream_ports: list[int], port: int, workdir: Path) -> Path:
    """``docker/nginx.conf`` with loopback upstreams and listen address; logs and temp files in ``workdir``."""
    text = (ROOT / "docker" / "nginx.conf").read_text()
    servers = "".join(f"\n    server 127.0.0.1:{p} max_fails=1 fail_timeout=10s;" for p in upstream_ports)
    text, n = re.subn(r"(upstream dfvo \{)(?:\n\s*server [^\n]+;)+", lambda m: m.group(1) + servers, text)
    assert n == 1, "docker/nginx.conf has no upstream block to point at the replicas"
    text, n = re.subn(r"listen 8080;", f"listen 127.0.0.1:{port};", text)
    assert n == 1
    text = text.replace("access_log /dev/stdout;", f"access_log {workdir}/access.log;")
    text = f"pid {workdir}/nginx.pid;\nerror_log {workdir}/error.log warn;\nuser root;\n" + text
    conf = workdir / "nginx.conf"
    conf.write_text(text)
    return conf


@pytest.fixture(scope="module")
def topology(tmp_path_factory: pytest.TempPathFactory, redis_binary: str) -> Iterator[tuple[str, list]]:
    workdir = tmp_path_factory.mktemp("gateway")
    redis = LocalRedis(redis_binary, workdir)
    redis.start()
    replicas, ports = [], [free_port(), free_port()]
    gateway: subprocess.Popen[bytes] | None = None
    try:
        for k, p in enumerate(ports):
            replicas.append(start_service(p, redis.url, {"DFVO_REPLICA_ID": f"replica-{k + 1}", "DFVO_WORKERS": "0"}))
        port = free_port()
        conf = gateway_config(ports, port, workdir)
        assert NGINX is not None
        gateway = subprocess.Popen([NGINX, "-p", str(workdir), "-c", str(conf), "-g", "daemon off;"],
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
        yield url, replicas
    finally:
        if gateway is not None:
            gateway.terminate()
            gateway.wait(10)
        for proc in replicas:
            if proc.poll() is None:
                proc.terminate()
                proc.wait(10)
        redis.stop()


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[StreamMessage], np.ndarray]:
    """The demo drive's frames as a client sends them, and the in-process positions (``dfvo run``'s)."""
    root = render_demo_sequence(tmp_path_factory.mktemp("drive") / "seq", frames=FRAMES)
    seq = open_sequence(root)
    vo = build_odometry(seq, SourceRecipe(DepthKind.STEREO, FlowKind.DIS, stereo_baseline_m=DEMO_BASELINE_M),
                        DfvoConfig())  # fmt: skip
    state, xyz = OdometryState(), []
    for frame in seq.frames(right=True):
        state, r = vo.process(state, frame)
        xyz.append(r.T_w_cur[:3, 3])
    messages = [StreamMessage(s.index, s.timestamp, s.image.read_bytes(), s.right_image.read_bytes())  # type: ignore[union-attr]
                for s in seq.specs]  # fmt: skip
    return messages, np.array(xyz)


def _positions(answers: list[dict]) -> np.ndarray:
    return np.array([a["pose"]["translation"] for a in answers])


def test_posted_frames_alternate_between_replicas_and_the_websocket_goes_through(
    topology: tuple[str, list], drive: tuple[list[StreamMessage], np.ndarray]
) -> None:
    url, _ = topology
    messages, expected = drive
    with DfvoClient(url) as c:
        sid = c.create_session(BODY)
        answers, served_by = [], []
        with httpx.Client(base_url=url, timeout=120) as h:
            for m in messages:
                parts = {"image": ("l.png", m.image, "image/png"), "right": ("r.png", m.right, "image/png")}
                r = h.post(f"/sessions/{sid}/frames", params={"frame_index": m.frame_index, "timestamp": m.timestamp},
                           files=parts)  # fmt: skip
                assert r.status_code == 200, r.text
                answers.append(r.json())
                served_by.append(r.headers["x-dfvo-replica"])
        assert set(served_by) == {"replica-1", "replica-2"}
        switches = sum(a != b for a, b in itertools.pairwise(served_by))
        assert switches >= len(messages) // 2  # round robin: the session's frames go back and forth
        assert np.abs(_positions(answers) - expected).max() <= 1e-6

        ws = c.create_session(BODY)
        streamed = list(c.stream(ws, messages))
        assert [a["frame_index"] for a in streamed] == list(range(FRAMES))
        assert np.abs(_positions(streamed) - expected).max() <= 1e-6


def test_a_replica_killed_mid_stream_leaves_the_stream_to_the_other(
    topology: tuple[str, list], drive: tuple[list[StreamMessage], np.ndarray]
) -> None:
    url, replicas = topology
    messages, expected = drive
    with DfvoClient(url) as c:
        sid = c.create_session(BODY)
        answers = [c.post_frame(sid, m) for m in messages[: KILL_AFTER + 1]]
        replicas[0].send_signal(signal.SIGKILL)  # after frame 25: the gateway has one replica left
        replicas[0].wait(10)
        answers += [c.post_frame(sid, m) for m in messages[KILL_AFTER + 1 :]]
        assert [a["frame_index"] for a in answers] == list(range(FRAMES))
        assert np.abs(_positions(answers) - expected).max() <= 1e-6
        final = np.array([r["pose"]["translation"] for r in c.http.get(f"/sessions/{sid}/trajectory").json()])
        assert np.abs(final - expected).max() <= 1e-6
