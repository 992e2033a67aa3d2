"""The deployment's topology without Docker: Debian's nginx, with the shipped ``docker/nginx.conf``, in front
of two ``dfvo serve`` processes sharing a private Redis. Frames posted through the gateway alternate between
the replicas, a WebSocket stream goes through its upgrade, and a replica killed mid-stream leaves the stream
to the other; every trajectory equals the in-process one (what ``dfvo run`` computes)."""

from __future__ import annotations

import itertools
import signal
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from service.api.protocol import StreamMessage
from service.bench.gateway import in_process_positions, nginx_binary
from service.bench.gateway import topology as gateway_topology
from service.client import DfvoClient
from service.demo import render_demo_sequence
from service.io.datasets import open_sequence
from tests.service.test_stream import BODY

NGINX = nginx_binary()
FRAMES, KILL_AFTER = 32, 25

pytestmark = [
    pytest.mark.redis,
    pytest.mark.skipif(NGINX is None, reason="no nginx on this machine (apt-get install nginx)"),
]


@pytest.fixture(scope="module")
def topology(tmp_path_factory: pytest.TempPathFactory, redis_binary: str) -> Iterator[tuple[str, list]]:
    with gateway_topology(redis_binary, tmp_path_factory.mktemp("gateway")) as (url, _, replicas):
        yield url, replicas


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[StreamMessage], np.ndarray]:
    """The demo drive's frames as a client sends them, and the in-process positions (``dfvo run``'s)."""
    seq = open_sequence(render_demo_sequence(tmp_path_factory.mktemp("drive") / "seq", frames=FRAMES))
    messages = [StreamMessage(s.index, s.timestamp, s.image.read_bytes(), s.right_image.read_bytes())  # type: ignore[union-attr]
                for s in seq.specs]  # fmt: skip
    return messages, in_process_positions(seq)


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


def test_the_load_mode_counts_every_answer_and_compares_every_trajectory(tmp_path: Path) -> None:
    from service.bench.gateway import bench_gateway_load

    root = render_demo_sequence(tmp_path / "seq", frames=4)
    r = bench_gateway_load(str(root), sessions=3, frames=4)
    assert r["answers_by_status"] == {200: 12, 201: 3} and r["refusals_without_retry_after"] == 0
    assert r["max_position_diff_vs_in_process_m"] <= 1e-6
    assert 0 < r["slowest_over_fastest"] <= 1 and r["rss_peak_mb_replicas_gateway_redis"] > 50
