"""A private Redis server for benchmarks and tests."""

from __future__ import annotations

import socket
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path

__all__ = ["LocalRedis", "free_port"]


class LocalRedis:
    """A private ``redis-server`` on a free loopback port with its own directory and no persistence
    (unless ``args`` ask for it): what the benchmarks and the tests store in, so that they never flush
    a Redis they did not start."""

    def __init__(self, binary: str, directory: Path, args: Sequence[str] = ("--appendonly", "no")) -> None:
        self.binary, self.directory, self.args = binary, directory, tuple(args)
        self.port = 0
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self, timeout_s: float = 10.0) -> None:
        """Start it (again on the same port after ``stop``) and return once it answers PING."""
        for _ in range(3):  # a free port can be taken between the probe and redis-server's bind
            port = self.port or free_port()
            if self._launch(port, timeout_s):
                self.port = port
                return
            if self.port:
                break
        log = self.directory / "redis.log"
        tail = log.read_text(errors="replace")[-2000:] if log.is_file() else ""
        raise RuntimeError(f"the private redis-server did not start:\n{tail}")

    def _launch(self, port: int, timeout_s: float) -> bool:
        import redis

        self.proc = subprocess.Popen(
            [self.binary, "--port", str(port), "--bind", "127.0.0.1", "--save", "", *self.args,
             "--dir", str(self.directory), "--logfile", str(self.directory / "redis.log")],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        client = redis.Redis(host="127.0.0.1", port=port, socket_connect_timeout=0.5, socket_timeout=0.5)
        deadline = time.monotonic() + timeout_s
        try:
            while time.monotonic() < deadline and self.proc.poll() is None:
                try:
                    if client.ping():
                        return True
                except (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError):
                    time.sleep(0.02)
        finally:
            client.close()
        self.stop()
        return False

    def stop(self) -> None:
        if self.proc is None:
            return
        proc, self.proc = self.proc, None
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
