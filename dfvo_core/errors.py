"""Exceptions raised by dfvo_core.

Expected tracking failures (too few correspondences, a rejected essential matrix) are *values* in
:class:`dfvo_core.types.FrameResult`; exceptions are for inputs a caller must fix::

    DfvoError
    ├── InvalidInputError      wrong shape, dtype, NaN/inf, empty input
    │   └── FrameOrderError    a frame index that does not follow the tracker state
    ├── ConfigError            an inconsistent configuration or camera
    └── StateError             a tracker state that cannot be decoded
"""

from __future__ import annotations

__all__ = ["ConfigError", "DfvoError", "FrameOrderError", "InvalidInputError", "StateError"]


class DfvoError(Exception):
    """Base class of every error raised by dfvo_core."""


class InvalidInputError(DfvoError, ValueError):
    """An array or value passed to the core has the wrong shape, dtype or content."""


class FrameOrderError(InvalidInputError):
    """A frame arrived out of order with respect to the tracker state."""


class ConfigError(DfvoError, ValueError):
    """A configuration or camera description is inconsistent."""


class StateError(DfvoError, ValueError):
    """A serialised tracker state is corrupt or of an unknown version."""
