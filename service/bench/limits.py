"""``dfvo bench limits``: what limits the tracking of a TUM RGB-D sequence with its depth files.

Three suspects, each measured on the auto trajectory's per-frame errors against the ground truth:

* **the ground truth's timing**: the errors with the ground truth shifted by -40…+40 ms (SLERP and
  linear interpolation of the 100 Hz mocap); a clear minimum away from 0 means the pairing, not the
  tracker, carries part of the error;
* **the depth**: how far in time each frame's depth image is from its colour image; the depth then
  belongs to a viewpoint turned by the angular speed times that offset (the errors of the least and the
  most misregistered third of the frames);
* **the flow on blurred frames**: the errors of the sharpest and the blurriest third of the frames
  (variance of the Laplacian), and of the slowest and fastest third by angular speed.

The same kind of motion rendered without blur, rolling shutter or depth error (``synthetic/handheld-turn``
in ``dfvo bench suite``) is the control.
"""

from __future__ import annotations

import tempfile
from itertools import pairwise
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from dfvo_core import DfvoConfig
from models.recipe import DepthKind, FlowKind
from models.registry import resolve_model_set
from service.io.datasets import open_sequence
from service.io.datasets.base import read_image
from service.io.datasets.tum import read_tum_list
from service.io.trajectory import TrajectoryFormat, read_trajectory
from service.runner import build_odometry, recipe_for, run_sequence

__all__ = ["bench_limits"]

SHIFTS_MS = tuple(range(-40, 41, 10))


def bench_limits(source: Path) -> dict[str, Any]:
    seq = open_sequence(source)
    if not seq.has_depth or not (source / "groundtruth.txt").is_file():
        raise ValueError(f"{source} is not a TUM RGB-D folder with depth files and ground truth")
    recipe = recipe_for(seq, DepthKind.IMAGE, FlowKind.MODEL, resolve_model_set("default"))
    vo = build_odometry(seq, recipe, DfvoConfig().merged({"map": {"enabled": False}}))  # the front end's limits
    with tempfile.TemporaryDirectory() as tmp:
        results = run_sequence(seq, vo, recipe.depth, Path(tmp) / "auto.txt").results
    stamps = {s.index: float(s.timestamp or 0.0) for s in seq.specs}
    gt = read_trajectory(source / "groundtruth.txt", TrajectoryFormat.TUM)
    gt_t = np.array([float(e.timestamp or 0.0) for e in gt])
    gt_p = np.array([e.T_w_c[:3, 3] for e in gt])
    slerp = Slerp(gt_t, Rotation.from_matrix([e.T_w_c[:3, :3] for e in gt]))

    def errors(shift_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rot, trans, speed = [], [], []
        for a, b in pairwise(results):
            ta, tb = stamps[a.frame_index] + shift_s, stamps[b.frame_index] + shift_s
            Ra, Rb = slerp([ta, tb])
            R_rel = Ra.inv() * Rb
            pa, pb = (np.array([np.interp(t, gt_t, gt_p[:, i]) for i in range(3)]) for t in (ta, tb))
            rot.append(np.degrees((R_rel.inv() * Rotation.from_matrix(b.T_ref_cur[:3, :3])).magnitude()))
            trans.append(1000 * np.linalg.norm(b.T_ref_cur[:3, 3] - Ra.inv().apply(pb - pa)))
            speed.append(np.degrees(R_rel.magnitude()))
        return np.array(rot), np.array(trans), np.array(speed)

    sweep = []
    for ms in SHIFTS_MS:
        rot, trans, _ = errors(ms / 1000)
        sweep.append({"shift_ms": ms, "rpe_deg": float(rot.mean()), "rpe_mm": float(trans.mean())})
    rot, trans, speed = errors(0.0)
    sharp = np.array([_sharpness(read_image(seq.specs[b.frame_index].image)) for _, b in pairwise(results)])  # type: ignore[arg-type]
    depth_rows = read_tum_list(source / "depth.txt")
    depth_t = np.array([s for s, _ in depth_rows])
    offsets = [1000 * float(np.min(np.abs(depth_t - stamps[r.frame_index]))) for r in results]
    # the depth of frame k-1 was seen this far (degrees) from its colour image: offset × angular speed
    fps = (len(results) - 1) / (stamps[results[-1].frame_index] - stamps[results[0].frame_index])
    misregistration = np.array(offsets[:-1]) / 1000 * speed * fps
    return {
        "sequence": str(source), "frames": len(results),
        "gt_shift": sweep,
        "depth_offset_ms": {"median": float(np.median(offsets)), "max": float(np.max(offsets))},
        "angular_speed_deg_per_frame": {"median": float(np.median(speed)), "max": float(np.max(speed))},
        "by_sharpness": _thirds(sharp, rot, trans, ("blurriest", "middle", "sharpest")),
        "by_angular_speed": _thirds(speed, rot, trans, ("slowest", "middle", "fastest")),
        "by_depth_misregistration_deg": _thirds(misregistration, rot, trans, ("least", "middle", "most")),
    }  # fmt: skip


def _sharpness(image: np.ndarray) -> float:
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def _thirds(key: np.ndarray, rot: np.ndarray, trans: np.ndarray, names: tuple[str, str, str]) -> list[dict[str, Any]]:
    order = np.argsort(key)
    out = []
    for name, part in zip(names, np.array_split(order, 3), strict=True):
        out.append({"third": name, "key_median": float(np.median(key[part])),
                    "rpe_deg": float(rot[part].mean()), "rpe_mm": float(trans[part].mean())})  # fmt: skip
    return out
