"""What every dataset reader produces: a lazily read :class:`Sequence` of frames."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from dfvo_core import Frame, Intrinsics
from dfvo_core.errors import InvalidInputError
from dfvo_core.frames import image_u8

__all__ = ["DatasetError", "FrameSpec", "Sequence", "read_image"]

F64 = NDArray[np.float64]


class DatasetError(InvalidInputError):
    """A dataset folder or file cannot be read as claimed."""


def read_image(path: Path) -> NDArray[np.uint8]:
    """Grey or BGR uint8 image; 16-bit images are reduced to 8 bits, alpha is dropped."""
    data = np.fromfile(path, dtype=np.uint8) if path.is_file() else None
    image = None if data is None or data.size == 0 else cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DatasetError(f"cannot decode image {path}")
    return image_u8(image)


def read_depth_png(path: Path, scale: float) -> NDArray[np.float32]:
    """16-bit depth PNG in metres (``value / scale``, e.g. 5000 for TUM); 0 stays invalid."""
    data = np.fromfile(path, dtype=np.uint8) if path.is_file() else None
    depth = None if data is None or data.size == 0 else cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if depth is None or depth.ndim != 2:
        raise DatasetError(f"cannot decode depth image {path}")
    out: NDArray[np.float32] = depth.astype(np.float32) / np.float32(scale)
    return out


@dataclass(frozen=True)
class FrameSpec:
    """Where one frame's data lives; read on demand."""

    index: int
    timestamp: float | None
    image: Path | None = None
    right_image: Path | None = None
    depth: Path | None = None


@dataclass
class Sequence:
    """A camera, its frames in order, and ground truth where the dataset has it."""

    name: str
    kind: str
    camera: Intrinsics
    specs: list[FrameSpec]
    baseline_m: float | None = None
    depth_scale: float = 5000.0
    ground_truth: dict[int, F64] | None = None  # frame index → T_w_c of this camera
    gt_timestamps: list[float] | None = None  # for TUM-style association
    frame_iter: Callable[[], Iterator[Frame]] | None = field(default=None, repr=False)  # e.g. a video decoder

    def __len__(self) -> int:
        return len(self.specs)

    @property
    def has_right(self) -> bool:
        return bool(self.specs) and all(s.right_image is not None for s in self.specs)

    @property
    def has_depth(self) -> bool:
        return any(s.depth is not None for s in self.specs)

    def sliced(self, start: int = 0, stop: int | None = None, step: int = 1) -> Sequence:
        """The frames at positions ``start:stop:step`` (Python's slice, ``start`` ≥ 0, ``step`` ≥ 1), each
        keeping its index, timestamp and ground truth: ``dfvo run --frames``. DatasetError when it leaves
        fewer than two."""
        if start < 0 or step < 1 or (stop is not None and stop < 0):
            raise DatasetError(f"a frame range needs start ≥ 0, stop ≥ 0 and step ≥ 1, got {start}:{stop}:{step}")
        specs = self.specs[start:stop:step]
        if len(specs) < 2:
            raise DatasetError(f"frames {start}:{'' if stop is None else stop}:{step} leave {len(specs)} of "
                               f"{len(self.specs)} frames of {self.name}; tracking needs two at least")  # fmt: skip
        keep = {s.index for s in specs}
        frame_iter = self.frame_iter

        def frames() -> Iterator[Frame]:  # a decoder's frames: those the range keeps, up to its last
            assert frame_iter is not None
            last = max(keep)
            for frame in frame_iter():
                if frame.index > last:
                    return
                if frame.index in keep:
                    yield frame

        return replace(self, specs=specs, frame_iter=None if frame_iter is None else frames)

    def frames(self, right: bool = False, depth: bool = False) -> Iterator[Frame]:
        if self.frame_iter is not None:
            yield from self.frame_iter()
            return
        for spec in self.specs:
            yield self.frame(spec, right, depth)

    def frame(self, spec: FrameSpec, right: bool = False, depth: bool = False) -> Frame:
        if spec.image is None:
            raise DatasetError(f"frame {spec.index} has no image")
        image = read_image(spec.image)
        right_image = None
        if right:
            if spec.right_image is None:
                raise DatasetError(f"frame {spec.index} has no right image")
            right_image = read_image(spec.right_image)
        depth_m = read_depth_png(spec.depth, self.depth_scale) if depth and spec.depth is not None else None
        return Frame(spec.index, image, spec.timestamp, right_image, depth_m)
