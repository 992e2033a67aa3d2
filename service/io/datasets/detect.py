"""Open whatever SOURCE points at: a KITTI odometry or raw, TUM or EuRoC folder, an image folder or a video."""

from __future__ import annotations

from pathlib import Path

from service.io.datasets.base import DatasetError, Sequence
from service.io.datasets.euroc import is_euroc, open_euroc
from service.io.datasets.folder import VIDEO_EXTENSIONS, open_folder, open_video
from service.io.datasets.kitti import is_kitti, open_kitti
from service.io.datasets.kitti_raw import is_kitti_raw, open_kitti_raw
from service.io.datasets.tum import is_tum, open_tum

__all__ = ["open_sequence"]


def open_sequence(source: str | Path, intrinsics: list[float] | None = None) -> Sequence:
    """``intrinsics`` (fx, fy, cx, cy[, k1, k2, p1, p2, k3]) override or supply the calibration."""
    root = Path(source)
    if not root.exists():
        raise DatasetError(f"{root} does not exist")
    if root.is_file() and root.suffix.lower() in VIDEO_EXTENSIONS:
        return open_video(root, intrinsics)
    if not root.is_dir():
        kinds = ", ".join(VIDEO_EXTENSIONS)
        raise DatasetError(f"{root} is a file but not a video ({kinds}): pass a video or a folder")
    if is_kitti(root):
        seq = open_kitti(root)
    elif is_tum(root):
        return open_tum(root, intrinsics)
    elif is_euroc(root):
        seq = open_euroc(root)
    elif is_kitti_raw(root):
        seq = open_kitti_raw(root)
    else:
        return open_folder(root, intrinsics)
    if intrinsics is not None:
        from dfvo_core import Intrinsics

        seq.camera = Intrinsics.from_values(intrinsics, seq.camera.width, seq.camera.height)
    return seq
