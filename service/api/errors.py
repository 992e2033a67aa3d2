"""Service errors and their HTTP mapping, in one place.

ServiceError                 status  code
├── Unauthorized             401     unauthorized         (API keys configured, none or a wrong one sent)
├── NotFound                 404     not_found            (an asset the viewer does not have)
├── SessionNotFound          404     session_not_found
├── FrameOutOfOrder          409     frame_out_of_order
├── TrajectoryHasGaps        409     trajectory_has_gaps  (a plain KITTI file cannot hold missing frames)
├── PayloadTooLarge          413     payload_too_large
├── UnsupportedMedia         415     unsupported_media_type
├── InvalidFrame             422     invalid_frame        (corrupt or truncated image, wrong size)
├── InvalidParameters        422     invalid_parameters   (session options the camera or tracker refuse)
├── TooManySessions          429     too_many_sessions    (Retry-After)
├── FrameRateExceeded        429     frame_rate_exceeded  (Retry-After; DFVO_MAX_FPS per session)
├── SessionBusy              503     session_busy         (Retry-After)
├── StoreUnavailable         503     store_unavailable    (Retry-After)
└── InferenceUnavailable     503     inference_unavailable (Retry-After; the worker pool could not start)
"""

from __future__ import annotations

# Names follow the HTTP problem they stand for (SessionNotFound → 404), hence no "Error" suffix.
# ruff: noqa: N818

__all__ = [
    "FrameOutOfOrder",
    "FrameRateExceeded",
    "InferenceUnavailable",
    "InvalidFrame",
    "InvalidParameters",
    "NotFound",
    "PayloadTooLarge",
    "ServiceError",
    "SessionBusy",
    "SessionNotFound",
    "StoreUnavailable",
    "TooManySessions",
    "TrajectoryHasGaps",
    "Unauthorized",
    "UnsupportedMedia",
]


class ServiceError(Exception):
    status = 500
    code = "internal_error"
    retry_after_s: int | None = None

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class Unauthorized(ServiceError):
    status, code = 401, "unauthorized"


class NotFound(ServiceError):
    status, code = 404, "not_found"


class SessionNotFound(ServiceError):
    status, code = 404, "session_not_found"


class FrameOutOfOrder(ServiceError):
    status, code = 409, "frame_out_of_order"


class TrajectoryHasGaps(ServiceError):
    status, code = 409, "trajectory_has_gaps"


class PayloadTooLarge(ServiceError):
    status, code = 413, "payload_too_large"


class UnsupportedMedia(ServiceError):
    status, code = 415, "unsupported_media_type"


class InvalidFrame(ServiceError):
    status, code = 422, "invalid_frame"


class InvalidParameters(ServiceError):
    status, code = 422, "invalid_parameters"


class TooManySessions(ServiceError):
    status, code, retry_after_s = 429, "too_many_sessions", 30


class FrameRateExceeded(ServiceError):
    status, code, retry_after_s = 429, "frame_rate_exceeded", 1


class SessionBusy(ServiceError):
    status, code, retry_after_s = 503, "session_busy", 1


class StoreUnavailable(ServiceError):
    status, code, retry_after_s = 503, "store_unavailable", 5


class InferenceUnavailable(ServiceError):
    status, code, retry_after_s = 503, "inference_unavailable", 5
