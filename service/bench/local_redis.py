"""A private Redis server for benchmarks and tests."""

from __future__ import annotations

import socket
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path

__all__ = ["LocalRedis", "LocalRedisCluster", "free_port"]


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


class LocalRedisCluster:
    """A private Redis Cluster on loopback: ``masters`` primaries with ``replicas_per_master`` replicas
    each (``redis-server --cluster-enabled``, joined by ``redis-cli --cluster create``), append-only files
    on, a node timeout of ``node_timeout_ms`` (how soon a dead primary's replica takes over) and full slot
    coverage not required (the other primaries keep answering while one fails over)."""

    def __init__(self, binary: str, directory: Path, masters: int = 3, replicas_per_master: int = 1,
                 node_timeout_ms: int = 1000) -> None:  # fmt: skip
        cli = Path(binary).with_name("redis-cli")
        self.cli = str(cli) if cli.is_file() else "redis-cli"
        # validity factor 0: a replica takes over however long ago it last heard from its primary (an idle
        # primary pings it only every 10 s, which the default factor counts against a failover)
        args = ("--cluster-enabled", "yes", "--cluster-config-file", "nodes.conf",
                "--cluster-node-timeout", str(node_timeout_ms), "--cluster-require-full-coverage", "no",
                "--cluster-replica-validity-factor", "0", "--appendonly", "yes",
                "--appendfsync", "everysec")  # fmt: skip
        self.nodes = [LocalRedis(binary, _mkdir(directory / f"node{k}"), args)
                      for k in range(masters * (1 + replicas_per_master))]  # fmt: skip
        self.masters, self.replicas_per_master = masters, replicas_per_master

    @property
    def startup_nodes(self) -> str:
        """``host:port,host:port,...``: what ``DFVO_REDIS_CLUSTER_NODES`` takes."""
        return ",".join(f"127.0.0.1:{n.port}" for n in self.nodes)

    @property
    def startup_nodes_alive(self) -> str:
        return ",".join(f"127.0.0.1:{n.port}" for n in self.nodes if n.proc is not None)

    def start(self, timeout_s: float = 30.0) -> None:
        """Start the nodes and join them; on any failure every node started is stopped again."""
        try:
            for node in self.nodes:
                node.port = _cluster_port()  # its bus listens 10000 above
                node.start()
            addresses = [f"127.0.0.1:{n.port}" for n in self.nodes]
            subprocess.run(
                [self.cli, "--cluster", "create", *addresses, "--cluster-replicas", str(self.replicas_per_master),
                 "--cluster-yes"],
                check=True, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=60,
            )  # fmt: skip
            self.wait_ok(timeout_s)
        except BaseException:
            self.stop()
            raise

    def wait_ok(self, timeout_s: float = 30.0) -> None:
        """Until every live node says ``cluster_state:ok`` and sees ``masters`` primaries serving slots."""
        import redis

        deadline = time.monotonic() + timeout_s
        while True:
            states = []
            for node in self.nodes:
                if node.proc is None:
                    continue
                client = redis.Redis(host="127.0.0.1", port=node.port, socket_timeout=1.0)
                try:
                    info = client.cluster("info")
                    ok = info.get("cluster_state") == "ok"
                    states.append(ok and int(info.get("cluster_size", 0)) == self.masters)
                except redis.exceptions.RedisError:
                    states.append(False)
                finally:
                    client.close()
            if states and all(states):
                return
            if time.monotonic() > deadline:
                raise RuntimeError(f"the private Redis Cluster did not become ok within {timeout_s} s")
            time.sleep(0.1)

    def node_serving(self, key: str) -> LocalRedis:
        """The node that is the primary for ``key``'s slot now."""
        import redis

        for node in self.nodes:
            if node.proc is None:
                continue
            client = redis.Redis(host="127.0.0.1", port=node.port, socket_timeout=1.0)
            try:
                slot = int(client.cluster("keyslot", key))
                for start, end, primary, *_ in client.cluster("slots"):
                    if start <= slot <= end:
                        port = int(primary[1])
                        return next(n for n in self.nodes if n.port == port)
            except redis.exceptions.RedisError:
                continue
            finally:
                client.close()
        raise RuntimeError(f"no live node knows the slot of {key}")

    def stop(self) -> None:
        for node in self.nodes:
            node.stop()


def _cluster_port() -> int:
    """A free port below 55536 whose cluster-bus port (10000 above) is free too."""
    import random

    for _ in range(200):
        port = random.randint(20000, 45000)
        try:
            for p in (port, port + 10000):
                with socket.socket() as s:
                    s.bind(("127.0.0.1", p))
        except OSError:
            continue
        return port
    raise RuntimeError("no free pair of loopback ports for a cluster node")


def _mkdir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path
