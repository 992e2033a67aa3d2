"""Where sessions live: Redis (shared by replicas, survives restarts) or in-process memory."""

from service.api.store.base import PoseRecord, SessionStore, StoreUnavailableError
from service.api.store.memory import MemoryStore

__all__ = ["MemoryStore", "PoseRecord", "SessionStore", "StoreUnavailableError"]
