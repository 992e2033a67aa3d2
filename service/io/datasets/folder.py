"""Plain image folders and video files; both need ``--intrinsics``."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from dfvo_core import Frame, Intrinsics
from service.io.datasets.base import DatasetError, FrameSpec, Sequence, read_image

__all__ = ["VIDEO_EXTENSIONS", "open_folder", "open_video"]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v")


def _need(intrinsics: list[float] | None, what: Path) -> list[float]:
    if intrinsics is None:
        raise DatasetError(f"{what} carries no calibration: pass --intrinsics fx,fy,cx,cy[,k1,k2,p1,p2,k3]")
    return intrinsics


def _stamp(path: Path) -> float | None:
    """EuRoC-style file names are nanosecond timestamps."""
    return int(path.stem) * 1e-9 if path.stem.isdigit() and len(path.stem) >= 16 else None


def open_folder(root: Path, intrinsics: list[float] | None) -> Sequence:
    files = sorted(p for p in root.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
    if not files:
        raise DatasetError(f"{root} holds no images")
    height, width = read_image(files[0]).shape[:2]
    camera = Intrinsics.from_values(_need(intrinsics, root), width, height)
    return Sequence(root.name, "folder", camera, [FrameSpec(i, _stamp(f), f) for i, f in enumerate(files)])


def open_video(path: Path, intrinsics: list[float] | None) -> Sequence:
    import av

    values = _need(intrinsics, path)
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            width, height = stream.codec_context.width, stream.codec_context.height
            count = stream.frames
    except av.error.FFmpegError as exc:  # its text carries FFmpeg's errno: say what FFmpeg said
        raise DatasetError(f"cannot read video {path}: {exc.strerror or 'FFmpeg cannot decode it'}") from exc
    except IndexError as exc:
        raise DatasetError(f"cannot read video {path}: it holds no video stream") from exc
    camera = Intrinsics.from_values(values, width, height)

    def frames() -> Iterator[Frame]:
        with av.open(str(path)) as container:
            for i, vf in enumerate(container.decode(video=0)):
                image = np.ascontiguousarray(vf.to_ndarray(format="bgr24"), dtype=np.uint8)
                yield Frame(i, image, None if vf.time is None else float(vf.time))

    specs = [FrameSpec(i, None) for i in range(count)]
    return Sequence(path.stem, "video", camera, specs, frame_iter=frames)
