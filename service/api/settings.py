"""Service settings from environment variables with the prefix ``DFVO_`` (e.g. ``DFVO_REDIS_URL``)."""

from __future__ import annotations

import os
import socket
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = ["Settings"]


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="DFVO_", frozen=True)

    redis_url: str | None = Field(
        None, description="redis://host:port/db (a cluster node's URL with ?cluster=true: a Redis Cluster); unset and "
        "no cluster nodes = in-process store (one process)",
    )
    redis_cluster_nodes: str | None = Field(
        None, description="host:port,host:port,...: some nodes of a Redis Cluster (the rest are discovered)",
    )
    redis_wait_replicas: int = Field(
        0, ge=0, le=16, description="a frame is acknowledged once this many replicas of its Redis primary have it "
        "(WAIT after the commit); 1 on a cluster with a replica per primary: a failover loses no acknowledged frame",
    )
    redis_wait_timeout_ms: int = Field(
        1000, ge=1, le=4000, description="how long a commit waits for its replicas (else 503); below the "
        "store's 5 s socket timeout, so that a slow WAIT is never taken for a connection that went away",
    )
    session_ttl_s: int = Field(3600, ge=10, description="idle sessions expire after this")
    max_sessions: int = Field(64, ge=1)
    max_body_bytes: int = Field(16 * 1024 * 1024, ge=1024)
    max_pixels: int = Field(4096 * 4096, ge=64 * 64)
    lock_timeout_s: float = Field(30.0, gt=0, description="per-session lock across replicas")
    api_keys: str | None = Field(None, description="comma-separated bearer tokens; unset = no authentication")
    workers: int | Literal["auto"] = Field(
        "auto", description="inference worker processes: auto = a pool for sessions that run a network, sized "
        "from the cores (classical sources stay in the request threads); N = a pool of N for every session; "
        "0 = everything in the request threads",
    )
    worker_queue: int = Field(16, ge=1, description="inference requests in flight across sessions (backpressure)")
    max_fps: float | None = Field(None, gt=0, description="frames per second per session (burst of 2 s); unset = any")
    model_dir: str | None = Field(None, description="folder of extra model sets, one sub-folder per set")
    precision: str = Field("exact", pattern="^(exact|fast|auto|bf16|int8)$", description="CNN inference path")
    replica_id: str = Field(
        default_factory=lambda: f"{socket.gethostname()}:{os.getpid()}",
        description="sent as X-Dfvo-Replica on every answer (which replica behind a gateway answered)",
    )

    @field_validator("workers")
    @classmethod
    def _workers_in_range(cls, v: int | str) -> int | str:
        if isinstance(v, int) and not 0 <= v <= 64:
            raise ValueError("workers must be auto or 0 to 64")
        return v

    def pool_workers(self, runs_networks: bool) -> int:
        """Worker processes for a session's recipe (0: measure in the request threads). auto: a pool only
        where a network runs and the machine has more than two cores, one worker per two cores, at most
        four. On two cores the request threads were as fast at half the memory (``dfvo bench load
        --in-thread``, README: The service), so auto keeps the networks in-process there."""
        if self.workers == "auto":
            cores = os.cpu_count() or 1
            return min(4, cores // 2) if runs_networks and cores > 2 else 0
        return int(self.workers)

    def key_set(self) -> frozenset[str]:
        return frozenset(k.strip() for k in (self.api_keys or "").split(",") if k.strip())
