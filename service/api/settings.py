"""Service settings from environment variables with the prefix ``DFVO_`` (e.g. ``DFVO_REDIS_URL``)."""

from __future__ import annotations

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = ["Settings"]


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="DFVO_", frozen=True)

    redis_url: str | None = Field(None, description="redis://host:port/db; unset = in-process store (one process)")
    session_ttl_s: int = Field(3600, ge=10, description="idle sessions expire after this")
    max_sessions: int = Field(64, ge=1)
    max_body_bytes: int = Field(16 * 1024 * 1024, ge=1024)
    max_pixels: int = Field(4096 * 4096, ge=64 * 64)
    lock_timeout_s: float = Field(30.0, gt=0, description="per-session lock across replicas")
    api_keys: str | None = Field(None, description="comma-separated bearer tokens; unset = no authentication")
    workers: int = Field(0, ge=0, le=64, description="inference worker processes; 0 = in the request threads")
    worker_queue: int = Field(16, ge=1, description="inference requests in flight across sessions (backpressure)")
    max_fps: float | None = Field(None, gt=0, description="frames per second per session (burst of 2 s); unset = any")
    model_dir: str | None = Field(None, description="folder of extra model sets, one sub-folder per set")
    precision: str = Field("exact", pattern="^(exact|fast|auto)$", description="CNN inference path")

    def key_set(self) -> frozenset[str]:
        return frozenset(k.strip() for k in (self.api_keys or "").split(",") if k.strip())
