"""Input frames and their preparation: validation, undistortion, resizing to the working resolution."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from dfvo_core.camera import Intrinsics, Undistorter
from dfvo_core.errors import InvalidInputError

__all__ = ["Frame", "FramePreparer", "PreparedFrame", "image_u8", "to_gray"]

Image = NDArray[np.uint8]


@dataclass(frozen=True)
class Frame:
    """One camera frame at its native resolution.

    ``image`` is (H,W) grey or (H,W,3) BGR uint8; ``right_image`` the rectified right view of a stereo
    pair; ``depth_m`` sensor depth in metres registered to ``image`` (0 = invalid);
    ``translation_norm_m`` a known translation length since the previous frame (diagnostic).
    """

    index: int
    image: Image
    timestamp: float | None = None
    right_image: Image | None = None
    depth_m: NDArray[np.floating] | None = None
    translation_norm_m: float | None = None


@dataclass(frozen=True)
class PreparedFrame:
    """A frame after undistortion: native-size views for sensors, and the working-size image."""

    index: int
    timestamp: float | None
    image_native: Image
    image_work: Image
    right_native: Image | None
    depth_native_m: NDArray[np.float32] | None
    camera_native: Intrinsics  # pinhole (undistorted) at native size
    camera_work: Intrinsics  # pinhole at the working size


def image_u8(decoded: NDArray[np.generic]) -> Image:
    """A decoded grey or BGR(A) image as the pipeline takes it: 16-bit reduced to 8 bits (the high byte),
    alpha dropped, contiguous uint8."""
    image = np.asarray(decoded)
    if image.dtype == np.uint16:
        image = np.right_shift(image, 8).astype(np.uint8)
    if image.ndim == 3 and image.shape[2] == 4:
        image = image[:, :, :3]
    return np.ascontiguousarray(image, dtype=np.uint8)


def to_gray(image: Image) -> Image:
    if image.ndim == 2:
        return image
    return np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), dtype=np.uint8)


def _check_image(image: NDArray[np.generic], camera: Intrinsics, name: str) -> Image:
    if not isinstance(image, np.ndarray) or image.size == 0:
        raise InvalidInputError(f"{name} must be a non-empty array")
    if image.dtype != np.uint8:
        raise InvalidInputError(f"{name} must be uint8, got {image.dtype}")
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        raise InvalidInputError(f"{name} must be (H,W) grey or (H,W,3) colour, got shape {image.shape}")
    if image.shape[:2] != (camera.height, camera.width):
        raise InvalidInputError(
            f"{name} is {image.shape[1]}x{image.shape[0]}, the camera is {camera.width}x{camera.height}"
        )
    return image.astype(np.uint8, copy=False)


class FramePreparer:
    """Undistorts frames of one camera and resizes them to the working size (INTER_AREA: anti-aliased)."""

    def __init__(self, camera: Intrinsics, working_size: tuple[int, int]) -> None:
        self.camera = camera
        self.undistorter = Undistorter(camera)
        self.camera_native = camera.undistorted()
        self.camera_work = self.camera_native.scaled_to(*working_size)
        self.working_size = working_size

    def prepare(self, frame: Frame) -> PreparedFrame:
        image = self.undistorter.image(_check_image(frame.image, self.camera, "image")).astype(np.uint8, copy=False)
        right = None
        if frame.right_image is not None:
            right = self.undistorter.image(_check_image(frame.right_image, self.camera, "right_image"))
            right = right.astype(np.uint8, copy=False)
        depth = None
        if frame.depth_m is not None:
            d = np.asarray(frame.depth_m)
            if d.shape != (self.camera.height, self.camera.width):
                raise InvalidInputError(f"depth is {d.shape}, the camera is {self.camera.height}x{self.camera.width}")
            depth = self.undistorter.image(np.nan_to_num(d.astype(np.float32), nan=0.0), nearest=True)
            depth = depth.astype(np.float32, copy=False)
        interp = cv2.INTER_AREA if self.working_size[0] < self.camera.width else cv2.INTER_LINEAR
        work = (
            image
            if self.working_size == self.camera.size
            else np.asarray(cv2.resize(image, self.working_size, interpolation=interp), dtype=np.uint8)
        )
        return PreparedFrame(
            frame.index, frame.timestamp, image, work, right, depth, self.camera_native, self.camera_work
        )

    def depth_to_work(self, depth_hw: NDArray[np.floating]) -> NDArray[np.float32]:
        """Nearest-neighbour resize of a depth map to the working size (no mixing across edges)."""
        d = np.asarray(depth_hw, dtype=np.float32)
        if (d.shape[1], d.shape[0]) == self.working_size:
            return d
        return np.asarray(cv2.resize(d, self.working_size, interpolation=cv2.INTER_NEAREST), dtype=np.float32)
