"""Shared fixtures: synthetic scenes with exact depth and flow, the location of ../shared, and a private
Redis server; the markers' rules (pyproject.toml's ``markers``) are enforced here."""

from __future__ import annotations

import posixpath
import shutil
from collections.abc import Generator, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from dfvo_core import FlowPair, Intrinsics
from dfvo_core.se3 import relative_se3
from dfvo_core.synthetic import StreetScene, exact_flow_pair, street_trajectory
from service.bench.local_redis import LocalRedis

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
CAMERA = Intrinsics(370.0, 368.0, 319.5, 95.5, 640, 192)
SLOW_S = 30.0  # a test's call taking longer than this without @pytest.mark.slow is reported

_running: list[pytest.Item] = []  # the test whose setup, call or teardown runs now


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Generator[None, object, object]:
    _running.append(item)
    try:
        return (yield)
    finally:
        _running.pop()


def _require_marker(marker: str, what: str) -> None:
    """Fail the running test (or its fixture) unless it carries ``marker``, so that ``-m 'not MARKER'``
    deselects everything that needs ``what``."""
    if not _running:
        pytest.fail(f"{what} is needed outside a test (at import or collection): use it inside a test or a fixture")
    item = _running[-1]
    if item.get_closest_marker(marker) is None:
        pytest.fail(f"{item.nodeid} needs {what} but is not marked @pytest.mark.{marker} (see pyproject.toml)",
                    pytrace=False)  # fmt: skip


def shared(path: str) -> Path:
    """A path under ../shared/data (``../models/...`` reaches ../shared/models), skipping the test with a
    clear message when it is absent. The test must be marked ``shared_data``, also when a fixture or a
    helper calls this: the check runs on every machine, with or without the shared folder."""
    name = f"../shared/{posixpath.normpath(f'data/{path}')}"
    _require_marker("shared_data", name)
    p = SHARED_DATA / path
    if not p.exists():
        pytest.skip(f"needs {name} (the shared folder is not beside this checkout)")
    return p


class RedisServer(LocalRedis):
    """A private ``redis-server`` for a test: tests flush and restart only a server they started."""

    def start(self, timeout_s: float = 10.0) -> None:
        _require_marker("redis", "a Redis server")
        super().start(timeout_s)


@pytest.fixture(scope="session")
def redis_binary() -> str:
    """The ``redis-server`` executable; tests using it (through any fixture) are marked ``redis``."""
    binary = shutil.which("redis-server")
    if binary is None:
        pytest.skip("needs redis-server on PATH: the Redis tests start a private one on a free loopback port "
                    "(e.g. apt-get install redis-server), or deselect them with -m 'not redis'")  # fmt: skip
    return binary


@pytest.fixture(scope="session")
def redis_server(redis_binary: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[RedisServer]:
    """One private Redis server for the whole session (nothing else uses it), shut down at the end."""
    server = RedisServer(redis_binary, tmp_path_factory.mktemp("redis"))
    server.start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture
def redis_url(redis_server: RedisServer) -> str:
    """The private server's URL, emptied for this test."""
    import redis

    _require_marker("redis", "a Redis server")
    with redis.Redis.from_url(redis_server.url) as r:
        r.flushall()
    return redis_server.url


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Every test that uses a Redis fixture (also through another fixture) is marked ``redis``; one that
    asks for it at run time (``request.getfixturevalue``) must be marked itself (``_require_marker``)."""
    for item in items:
        if "redis_binary" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.redis)


_unmarked_slow: list[tuple[str, float]] = []


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    if report.when == "call" and report.duration > SLOW_S and "slow" not in report.keywords:
        _unmarked_slow.append((report.nodeid, report.duration))


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    if _unmarked_slow:
        terminalreporter.section(f"tests over {SLOW_S:.0f} s without @pytest.mark.slow")
        for nodeid, seconds in _unmarked_slow:
            terminalreporter.write_line(f"{seconds:7.1f}s {nodeid}")


@dataclass(frozen=True)
class SyntheticSequence:
    camera: Intrinsics
    poses: list[np.ndarray]  # T_w_c
    depths: list[np.ndarray]
    images: list[np.ndarray]

    def flow(self, k: int) -> FlowPair:
        """Exact flow between frames k-1 and k."""
        return exact_flow_pair(self.depths[k - 1], self.depths[k], self.camera.K, self.T_ref_cur(k))

    def T_ref_cur(self, k: int) -> np.ndarray:
        return relative_se3(self.poses[k - 1], self.poses[k])


@pytest.fixture(scope="session")
def street() -> SyntheticSequence:
    scene = StreetScene(seed=3)
    poses = street_trajectory(8, step_m=1.0, seed=3)
    rendered = [scene.render(CAMERA, T) for T in poses]
    return SyntheticSequence(CAMERA, poses, [d for _, d in rendered], [i for i, _ in rendered])
