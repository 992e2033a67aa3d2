"""TUM RGB-D folders: ``rgb.txt``, optional ``depth.txt`` and ``groundtruth.txt``, and intrinsics
from ``camera.txt`` (``fx 517.3`` … ``dist k1 k2 p1 p2 k3``, and optionally ``depth_scale``, the depth
PNGs' value per metre: TUM's 5000 when absent) or ``--intrinsics``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dfvo_core import Intrinsics
from service.io.datasets.base import DatasetError, FrameSpec, Sequence, read_image

__all__ = ["associate", "is_tum", "open_tum", "read_tum_list"]

MAX_DT_S = 0.02  # association tolerance of the TUM tools and the reference


def is_tum(root: Path) -> bool:
    return (root / "rgb.txt").is_file()


def read_tum_list(path: Path) -> list[tuple[float, str]]:
    rows = []
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            stamp, name = line.split()[:2]
            rows.append((float(stamp), name))
    return rows


def associate(stamps: list[float], others: list[float], max_dt: float = MAX_DT_S) -> list[int | None]:
    """Index into ``others`` of the nearest timestamp within ``max_dt`` of each stamp, else None."""
    if not others:
        return [None] * len(stamps)
    arr = np.asarray(others)
    out: list[int | None] = []
    for s in stamps:
        j = int(np.argmin(np.abs(arr - s)))
        out.append(j if abs(arr[j] - s) <= max_dt else None)
    return out


def _camera_values(path: Path) -> dict[str, list[float]]:
    values: dict[str, list[float]] = {}
    for line in path.read_text().splitlines():
        parts = line.split("#")[0].split()
        if len(parts) >= 2:
            values[parts[0]] = [float(v) for v in parts[1:]]
    return values


def _read_camera(path: Path, values: dict[str, list[float]], width: int, height: int) -> Intrinsics:
    try:
        base = [values["fx"][0], values["fy"][0], values["cx"][0], values["cy"][0]]
    except KeyError as exc:
        raise DatasetError(f"{path} lacks {exc}") from exc
    return Intrinsics.from_values(base + values.get("dist", []), width, height)


def open_tum(root: Path, intrinsics: list[float] | None = None) -> Sequence:
    rgb = read_tum_list(root / "rgb.txt")
    if not rgb:
        raise DatasetError(f"{root / 'rgb.txt'} lists no images")
    height, width = read_image(root / rgb[0][1]).shape[:2]
    has_camera = (root / "camera.txt").is_file()
    named = _camera_values(root / "camera.txt") if has_camera else {}
    if intrinsics is not None:
        camera = Intrinsics.from_values(intrinsics, width, height)
    elif has_camera:
        camera = _read_camera(root / "camera.txt", named, width, height)
    else:
        raise DatasetError(f"{root} has no camera.txt: pass --intrinsics fx,fy,cx,cy[,k1,k2,p1,p2,k3]")
    stamps = [s for s, _ in rgb]
    depth_rows = read_tum_list(root / "depth.txt") if (root / "depth.txt").is_file() else []
    depth_idx = associate(stamps, [s for s, _ in depth_rows])
    specs = [
        FrameSpec(i, s, root / name, None, None if j is None else root / depth_rows[j][1])
        for i, ((s, name), j) in enumerate(zip(rgb, depth_idx, strict=True))
    ]
    gt, gt_stamps = None, None
    if (root / "groundtruth.txt").is_file():
        from service.io.trajectory import TrajectoryFormat, read_trajectory

        entries = read_trajectory(root / "groundtruth.txt", TrajectoryFormat.TUM)
        gt_stamps = [float(e.timestamp or 0.0) for e in entries]
        gt_idx = associate(stamps, gt_stamps)
        gt = {i: entries[j].T_w_c for i, j in enumerate(gt_idx) if j is not None}
    # a camera.txt may name its depth images' scale (``depth_scale 256``: metres = value / 256); TUM's is 5000
    scale = named.get("depth_scale", [5000.0])[0]
    if not scale > 0:
        raise DatasetError(f"{root / 'camera.txt'}: depth_scale must be positive, not {scale}")
    return Sequence(root.name, "tum", camera, specs, depth_scale=scale, ground_truth=gt, gt_timestamps=gt_stamps)
