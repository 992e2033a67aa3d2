"""Prometheus metrics: frames, per-stage latency, active sessions (one registry per app)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

__all__ = ["ServiceMetrics"]

_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0)


class ServiceMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.frames = Counter("dfvo_frames", "frames processed", ["method", "state"], registry=self.registry)
        self.replayed = Counter("dfvo_frames_replayed", "repeated frame indices answered again", registry=self.registry)
        self.rejected = Counter(
            "dfvo_frames_rejected", "frames answered with an error", ["code"], registry=self.registry
        )
        self.stage = Histogram("dfvo_stage_seconds", "time per pipeline stage", ["stage"], buckets=_BUCKETS_S,
                               registry=self.registry)  # fmt: skip
        self.frame = Histogram("dfvo_frame_seconds", "time per frame in the service (decode to commit)",
                               buckets=_BUCKETS_S, registry=self.registry)  # fmt: skip
        self.sessions = Gauge("dfvo_active_sessions", "sessions in the store", registry=self.registry)
        self.pool_queue = Gauge("dfvo_pool_queue_depth", "inference requests in flight", registry=self.registry)
