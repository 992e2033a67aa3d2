"""A synthetic drive written as a TUM RGB-D folder, with exact depth and poses.

:class:`~dfvo_core.synthetic.StreetScene` (with a skyline) seen along a
:func:`~dfvo_core.synthetic.street_trajectory` at 10 Hz, 0.8 m a frame, by a KITTI-like 640×192 camera:
``rgb/`` (grey PNG), ``depth/`` (16-bit PNG, metres × 256 as KITTI's depth maps, to 256 m; the sky 0),
``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` and ``camera.txt`` (with its ``depth_scale``). What the
local map does on driving, against exact ground truth (``dfvo bench tracks --only street``).
"""

from __future__ import annotations

from pathlib import Path

from dfvo_core import Intrinsics
from dfvo_core.synthetic import StreetScene, street_trajectory
from service.io.handheld import write_tum_sequence

__all__ = ["STREET_CAMERA", "STREET_FPS", "render_street_sequence"]

STREET_CAMERA = Intrinsics(360.0, 360.0, 319.5, 95.5, 640, 192)
STREET_FPS = 10.0
STREET_STEP_M = 0.8
_DEPTH_SCALE = 256.0


def render_street_sequence(root: Path, frames: int = 60, seed: int = 0) -> Path:
    """Render ``frames`` frames of the drive into ``root``; a folder that already holds this exact sequence
    (``sequence.txt`` matches) is kept as it is."""
    cam = STREET_CAMERA
    stamp = f"street seed {seed}, {frames} frames, {STREET_STEP_M} m a frame, camera {cam.K.ravel().tolist()}\n"
    if (root / "sequence.txt").is_file() and (root / "sequence.txt").read_text() == stamp:
        return root
    scene = StreetScene(seed, sky=True)
    poses = street_trajectory(frames, step_m=STREET_STEP_M, seed=seed)
    views = (scene.render(cam, T_w_c) for T_w_c in poses)
    return write_tum_sequence(root, views, poses, STREET_FPS, cam, _DEPTH_SCALE, stamp)
