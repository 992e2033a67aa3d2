"""EuRoC MAV folders (``mav0/cam0/data/*.png``, ``data.csv``, ``sensor.yaml``) with ground truth from
``groundtruth_body_20hz.txt`` (TUM-like, seconds) or ``mav0/state_groundtruth_estimate0/data.csv``."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from dfvo_core import Intrinsics
from service.io.datasets.base import DatasetError, FrameSpec, Sequence, read_image
from service.io.datasets.tum import associate

__all__ = ["is_euroc", "open_euroc"]


def _cam_dir(root: Path) -> Path | None:
    for cand in (root / "mav0" / "cam0", root / "cam0", root):
        if (cand / "sensor.yaml").is_file() and (cand / "data").is_dir():
            return cand
    return None


def is_euroc(root: Path) -> bool:
    return _cam_dir(root) is not None


def _read_sensor(path: Path, width: int, height: int) -> tuple[Intrinsics, NDArray[np.float64]]:
    def values(node: cv2.FileNode) -> list[float]:
        return [node.at(i).real() for i in range(node.size())] if node.isSeq() else []

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        intr = values(fs.getNode("intrinsics"))
        dist = values(fs.getNode("distortion_coefficients"))
        t_bs = fs.getNode("T_BS")
        t_bs_data = values(t_bs.getNode("data")) if t_bs.isMap() else []
    finally:
        fs.release()
    if len(intr) != 4:
        raise DatasetError(f"{path} lacks the 4 pinhole intrinsics")
    camera = Intrinsics.from_values([*intr, *dist], width, height)
    T_BS = np.array(t_bs_data).reshape(4, 4) if len(t_bs_data) == 16 else np.eye(4)
    return camera, T_BS


def _ground_truth(root: Path) -> tuple[list[float], list[NDArray[np.float64]]] | None:
    """Body poses T_W_B by time (s)."""
    tum = root / "groundtruth_body_20hz.txt"
    csv = root / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    rows: list[list[float]] = []
    if tum.is_file():
        rows = [
            [float(v) for v in row.split()] for row in tum.read_text().splitlines() if row.strip() and row[0] != "#"
        ]
        stamps = [r[0] for r in rows]
        quats = [r[4:8] for r in rows]  # x y z w
    elif csv.is_file():
        rows = [
            [float(v) for v in row.split(",")] for row in csv.read_text().splitlines() if row.strip() and row[0] != "#"
        ]
        stamps = [r[0] * 1e-9 for r in rows]
        quats = [[r[5], r[6], r[7], r[4]] for r in rows]  # qw qx qy qz → x y z w
    else:
        return None
    poses = []
    for r, q in zip(rows, quats, strict=True):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(q).as_matrix()
        T[:3, 3] = r[1:4]
        poses.append(T)
    return stamps, poses


def open_euroc(root: Path) -> Sequence:
    cam = _cam_dir(root)
    if cam is None:
        raise DatasetError(f"{root} is not a EuRoC folder")
    rows = [row.split(",") for row in (cam / "data.csv").read_text().splitlines() if row.strip() and row[0] != "#"]
    if not rows:
        raise DatasetError(f"{cam / 'data.csv'} lists no images")
    stamps = [int(r[0]) * 1e-9 for r in rows]
    files = [cam / "data" / r[1].strip() for r in rows]
    height, width = read_image(files[0]).shape[:2]
    camera, T_BS = _read_sensor(cam / "sensor.yaml", width, height)
    specs = [FrameSpec(i, s, f) for i, (s, f) in enumerate(zip(stamps, files, strict=True))]
    gt = None
    found = _ground_truth(root)
    if found is not None:
        gt_stamps, body = found
        idx = associate(stamps, gt_stamps)
        gt = {i: body[j] @ T_BS for i, j in enumerate(idx) if j is not None}
    return Sequence(root.name, "euroc", camera, specs, ground_truth=gt)
