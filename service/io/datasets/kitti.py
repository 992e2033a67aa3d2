"""KITTI odometry folders: ``image_0/`` (or ``image_2/``), optional ``image_1/``/``image_3/``,
``calib.txt`` (labelled ``P0: …`` or unlabelled rows), optional ``times.txt`` and ``poses.txt``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from dfvo_core import Intrinsics
from service.io.datasets.base import DatasetError, FrameSpec, Sequence, read_image

__all__ = ["is_kitti", "open_kitti", "read_calib", "read_kitti_poses"]

_IMAGE_EXT = (".png", ".jpg", ".jpeg")


def is_kitti(root: Path) -> bool:
    return (root / "calib.txt").is_file() and ((root / "image_0").is_dir() or (root / "image_2").is_dir())


def read_calib(path: Path) -> dict[str, NDArray[np.float64]]:
    """Projection matrices (rows of 12 numbers) by name (``P0``…, ``P_rect_02``…); unlabelled rows are
    named P0, P1, … in order; rows that are not numbers are skipped."""
    mats: dict[str, NDArray[np.float64]] = {}
    for i, line in enumerate(row for row in path.read_text().splitlines() if row.strip()):
        label, _, rest = line.partition(":")
        name, values = (label.strip(), rest) if rest else (f"P{i}", line)
        try:
            nums = [float(v) for v in values.split()]
        except ValueError:
            continue  # e.g. calib_time in KITTI raw calibration files
        if len(nums) == 12:
            mats[name] = np.array(nums).reshape(3, 4)
    if not mats:
        raise DatasetError(f"{path}: no 3x4 projection matrices")
    return mats


def read_kitti_poses(path: Path) -> dict[int, NDArray[np.float64]]:
    from service.io.trajectory import read_trajectory

    return {int(e.key): e.T_w_c for e in read_trajectory(path)}


def _images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in _IMAGE_EXT)


def open_kitti(root: Path) -> Sequence:
    left, right, p_left, p_right = ("image_0", "image_1", "P0", "P1")
    if not (root / left).is_dir():
        left, right, p_left, p_right = ("image_2", "image_3", "P2", "P3")
    calib = read_calib(root / "calib.txt")
    if p_left not in calib:
        raise DatasetError(f"{root / 'calib.txt'} has no {p_left} row for {left}/")
    images = _images(root / left)
    if not images:
        raise DatasetError(f"{root / left} holds no images")
    height, width = read_image(images[0]).shape[:2]
    P = calib[p_left]
    camera = Intrinsics(P[0, 0], P[1, 1], P[0, 2], P[1, 2], width, height)
    baseline = None
    rights: list[Path | None] = [None] * len(images)
    if (root / right).is_dir() and p_right in calib:
        # P_right[0,3] = −fx·B relative to camera 0; the pair's baseline is the difference
        baseline = abs(calib[p_right][0, 3] - P[0, 3]) / P[0, 0]
        rights = [root / right / p.name for p in images]
        if not all(r is not None and r.is_file() for r in rights):
            raise DatasetError(f"{root / right} does not hold a right image for every left image")
    times = None
    if (root / "times.txt").is_file():
        times = [float(v) for v in (root / "times.txt").read_text().split()]
    specs = [
        FrameSpec(i, times[i] if times and i < len(times) else None, img, rights[i]) for i, img in enumerate(images)
    ]
    gt = read_kitti_poses(root / "poses.txt") if (root / "poses.txt").is_file() else None
    return Sequence(root.name, "kitti", camera, specs, baseline_m=baseline, ground_truth=gt)
