"""Pinhole camera with OpenCV distortion, and its rescaling to the working resolution.

Pixel convention: pixel centres at integer coordinates, x = column, y = row (OpenCV's). Resizing an
image from W to W' columns with ``cv2.resize`` maps x to ``(x + 0.5)·W'/W − 0.5``, so a correct
rescale is ``fx' = fx·sx`` and ``cx' = (cx + 0.5)·sx − 0.5`` (the reference implementation uses
``cx·sx`` and a hard-coded raw KITTI size, which is off by up to 1.6 % on KITTI 00–03).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from dfvo_core.errors import ConfigError, InvalidInputError

__all__ = ["Intrinsics", "Undistorter"]


@dataclass(frozen=True)
class Intrinsics:
    """Camera intrinsics at an image size of ``width`` x ``height`` pixels.

    ``distortion`` holds OpenCV's (k1, k2, p1, p2, k3); all zeros means an ideal pinhole.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        # plain Python numbers whatever the caller passed (NumPy scalars change the precision of
        # mixed arithmetic with float32 arrays under NumPy 2's promotion rules)
        for name in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, name, float(getattr(self, name)))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "distortion", tuple(float(v) for v in self.distortion))
        values = (self.fx, self.fy, self.cx, self.cy, *self.distortion)
        if not all(np.isfinite(v) for v in values):
            raise ConfigError("intrinsics must be finite numbers")
        if self.fx <= 0 or self.fy <= 0:
            raise ConfigError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if self.width <= 0 or self.height <= 0:
            raise ConfigError(f"image size must be positive, got {self.width}x{self.height}")
        if len(self.distortion) != 5:
            raise ConfigError("distortion must have 5 values (k1, k2, p1, p2, k3)")

    @classmethod
    def from_values(cls, values: list[float] | tuple[float, ...], width: int, height: int) -> Intrinsics:
        """From ``fx, fy, cx, cy`` optionally followed by 1–5 distortion values (k1 k2 p1 p2 k3)."""
        if not 4 <= len(values) <= 9:
            raise ConfigError("intrinsics need fx,fy,cx,cy and at most 5 distortion values")
        dist = [float(v) for v in values[4:]] + [0.0] * (9 - len(values))
        return cls(
            float(values[0]),
            float(values[1]),
            float(values[2]),
            float(values[3]),
            width,
            height,
            (dist[0], dist[1], dist[2], dist[3], dist[4]),
        )

    @property
    def K(self) -> NDArray[np.float64]:
        """3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def is_distorted(self) -> bool:
        return any(v != 0.0 for v in self.distortion)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return self.width, self.height

    def scaled_to(self, width: int, height: int) -> Intrinsics:
        """Intrinsics of the same camera after ``cv2.resize`` to ``width`` x ``height`` (distortion kept)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            width,
            height,
            self.distortion,
        )

    def undistorted(self) -> Intrinsics:
        """The pinhole camera that :class:`Undistorter` produces (same K, no distortion)."""
        return Intrinsics(self.fx, self.fy, self.cx, self.cy, self.width, self.height)


@dataclass(frozen=True)
class Undistorter:
    """Removes lens distortion from images of one camera, keeping its camera matrix."""

    camera: Intrinsics

    @cached_property
    def _remap(self) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        K = self.camera.K
        map_x, map_y = cv2.initUndistortRectifyMap(
            K, np.array(self.camera.distortion), None, K, self.camera.size, cv2.CV_32FC1
        )
        return np.asarray(map_x, dtype=np.float32), np.asarray(map_y, dtype=np.float32)

    def image(self, image: NDArray[Any], nearest: bool = False) -> NDArray[Any]:
        """Undistort an image (or a depth map with ``nearest=True``) of the camera's native size."""
        if not self.camera.is_distorted:
            return image
        if image.shape[1] != self.camera.width or image.shape[0] != self.camera.height:
            raise InvalidInputError(
                f"image is {image.shape[1]}x{image.shape[0]}, camera is {self.camera.width}x{self.camera.height}"
            )
        map_x, map_y = self._remap
        interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
        return np.asarray(cv2.remap(image, map_x, map_y, interp, borderMode=cv2.BORDER_CONSTANT))
