"""Synthetic hand-held RGB-D sequences written exactly as TUM RGB-D lays a sequence out.

:class:`~dfvo_core.synthetic.RoomScene` seen along a :func:`~dfvo_core.synthetic.handheld_trajectory`,
at 30 Hz, with a Kinect-like camera: ``rgb/`` (grey PNG), ``depth/`` (16-bit PNG, metres × 5000, exact
to 0.2 mm), ``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` (TUM rows, camera-to-world) and
``camera.txt``. Any tool that reads TUM (``dfvo run``, ``dfvo bench suite``, evo) reads it unchanged.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from dfvo_core import Intrinsics
from dfvo_core.synthetic import HANDHELD_MOTIONS, RoomScene, handheld_trajectory
from service.io.trajectory import PoseEntry, TrajectoryFormat, write_trajectory

__all__ = ["HANDHELD_CAMERA", "HANDHELD_FPS", "render_handheld_sequence"]

HANDHELD_CAMERA = Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
HANDHELD_FPS = 30.0
_DEPTH_SCALE = 5000.0


def render_handheld_sequence(
    root: Path, motion: str, frames: int = 120, seed: int = 0, camera: Intrinsics = HANDHELD_CAMERA
) -> Path:
    """Render ``frames`` frames of ``motion`` (one of ``HANDHELD_MOTIONS``) into ``root``; a folder
    that already holds this exact sequence (``sequence.txt`` matches) is kept as it is."""
    if motion not in HANDHELD_MOTIONS:
        raise ValueError(f"motion must be one of {HANDHELD_MOTIONS}, not {motion!r}")
    size = f"{camera.width}x{camera.height}"
    stamp = f"room seed {seed}, {motion}, {frames} frames, camera {camera.K.ravel().tolist()} {size}\n"
    if (root / "sequence.txt").is_file() and (root / "sequence.txt").read_text() == stamp:
        return root
    scene = RoomScene(seed)
    poses = handheld_trajectory(frames, motion, seed, HANDHELD_FPS)
    for sub in ("rgb", "depth"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    names = []
    for k, T_w_c in enumerate(poses):
        grey, depth = scene.render(camera, T_w_c)
        name = f"{k / HANDHELD_FPS:.6f}.png"
        cv2.imwrite(str(root / "rgb" / name), grey)
        cv2.imwrite(str(root / "depth" / name), np.clip(np.rint(depth * _DEPTH_SCALE), 0, 65535).astype(np.uint16))
        names.append(name)
    for sub in ("rgb", "depth"):
        rows = "".join(f"{k / HANDHELD_FPS:.6f} {sub}/{name}\n" for k, name in enumerate(names))
        (root / f"{sub}.txt").write_text(f"# timestamp filename\n{rows}")
    entries = [PoseEntry(k, T, k / HANDHELD_FPS) for k, T in enumerate(poses)]
    write_trajectory(root / "groundtruth.txt", entries, TrajectoryFormat.TUM)
    (root / "camera.txt").write_text(
        f"# synthetic pinhole camera, no distortion\nfx {camera.fx}\nfy {camera.fy}\ncx {camera.cx}\ncy {camera.cy}\n"
        f"# depth PNG: metres = value / {_DEPTH_SCALE:g}\n"
    )
    (root / "sequence.txt").write_text(stamp)
    return root
