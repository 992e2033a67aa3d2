"""Per-session limits of this replica: the frame rate (``DFVO_MAX_FPS``)."""

from __future__ import annotations

import threading
from collections.abc import Callable

from service.api.errors import FrameRateExceeded

__all__ = ["RateLimiter"]


class RateLimiter:
    """A token bucket per session: ``rate`` frames per second sustained, bursts of two seconds; no limit
    when ``rate`` is None."""

    def __init__(self, rate: float | None, clock: Callable[[], float]) -> None:
        self.rate, self._clock = rate, clock
        self._buckets: dict[str, tuple[float, float]] = {}  # session → (tokens, last refill)
        self._lock = threading.Lock()

    def admit(self, session_id: str) -> None:
        """Take a token, or raise 429 ``frame_rate_exceeded`` (Retry-After)."""
        rate = self.rate
        if rate is None:
            return
        now = self._clock()
        with self._lock:
            tokens, last = self._buckets.get(session_id, (2.0 * rate, now))
            tokens = min(2.0 * rate, tokens + (now - last) * rate)
            if tokens < 1.0:
                self._buckets[session_id] = (tokens, now)
                raise FrameRateExceeded(f"more than {rate:g} frames per second for this session; slow down")
            self._buckets[session_id] = (tokens - 1.0, now)

    def forget(self, session_id: str) -> None:
        self._buckets.pop(session_id, None)
