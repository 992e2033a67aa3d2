"""KITTI raw drives: ``image_00/data`` … ``image_03/data`` with ``calib_cam_to_cam.txt`` (``P_rect_0i``)
beside the drive, in its parent (KITTI's own layout) or in a ``calib_*`` folder; ``timestamps.txt``."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path

from dfvo_core import Intrinsics
from service.io.datasets.base import DatasetError, FrameSpec, Sequence, read_image
from service.io.datasets.kitti import read_calib

__all__ = ["is_kitti_raw", "open_kitti_raw"]

_PAIRS = (("image_00", "image_01", "P_rect_00", "P_rect_01"), ("image_02", "image_03", "P_rect_02", "P_rect_03"))


def _calib_file(root: Path) -> Path | None:
    candidates = [root / "calib_cam_to_cam.txt", root.parent / "calib_cam_to_cam.txt"]
    candidates += sorted(root.glob("calib_*/calib_cam_to_cam.txt"))
    return next((c for c in candidates if c.is_file()), None)


def is_kitti_raw(root: Path) -> bool:
    return any((root / left / "data").is_dir() for left, *_ in _PAIRS) and _calib_file(root) is not None


def _stamps(path: Path) -> list[float] | None:
    if not path.is_file():
        return None
    rows = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    try:
        times = [datetime.fromisoformat(r[:26]) for r in rows]  # nanoseconds trimmed to microseconds
    except ValueError as exc:
        raise DatasetError(f"{path}: unreadable timestamp") from exc
    return [(t - times[0]).total_seconds() for t in times]


def open_kitti_raw(root: Path) -> Sequence:
    calib_path = _calib_file(root)
    if calib_path is None:
        raise DatasetError(f"{root}: no calib_cam_to_cam.txt beside, above or in calib_*/")
    calib = read_calib(calib_path)
    left, right, p_left, p_right = next(p for p in _PAIRS if (root / p[0] / "data").is_dir())
    images = sorted(p for p in (root / left / "data").iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    if not images or p_left not in calib:
        raise DatasetError(f"{root}: no images in {left}/data or no {p_left} in {calib_path}")
    height, width = read_image(images[0]).shape[:2]
    P = calib[p_left]
    camera = Intrinsics(P[0, 0], P[1, 1], P[0, 2], P[1, 2], width, height)
    rights: list[Path | None] = [None] * len(images)
    baseline = None
    if (root / right / "data").is_dir() and p_right in calib:
        cand = [root / right / "data" / p.name for p in images]
        if all(c.is_file() for c in cand):
            rights = list(cand)
            baseline = abs(calib[p_right][0, 3] - P[0, 3]) / P[0, 0]
    stamps = _stamps(root / left / "timestamps.txt")
    specs = [
        FrameSpec(i, stamps[i] if stamps and i < len(stamps) else None, p, rights[i]) for i, p in enumerate(images)
    ]
    return Sequence(root.name, "kitti_raw", camera, specs, baseline_m=baseline)
