"""Synthetic hand-held RGB-D sequences written exactly as TUM RGB-D lays a sequence out.

:class:`~dfvo_core.synthetic.RoomScene` seen along a :func:`~dfvo_core.synthetic.handheld_trajectory`,
at 30 Hz, with a Kinect-like camera: ``rgb/`` (grey PNG), ``depth/`` (16-bit PNG, metres × 5000, exact
to 0.2 mm), ``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` (TUM rows, camera-to-world) and
``camera.txt``. ``fast-turn`` frames are motion-blurred: each image is the mean of renders across its
exposure (:data:`HANDHELD_EXPOSURE`), its depth and pose those of the exposure's middle. Any tool that
reads TUM (``dfvo run``, ``dfvo bench suite``, evo) reads it unchanged.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from dfvo_core import Intrinsics
from dfvo_core.synthetic import HANDHELD_MOTIONS, RoomScene, handheld_trajectory
from service.io.trajectory import PoseEntry, TrajectoryFormat, write_trajectory

__all__ = ["HANDHELD_CAMERA", "HANDHELD_EXPOSURE", "HANDHELD_FPS", "render_handheld_sequence", "write_tum_sequence"]

HANDHELD_CAMERA = Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
HANDHELD_FPS = 30.0
HANDHELD_EXPOSURE = {"fast-turn": 0.6}  # motion blur: the exposure in frames (none for the others)
_DEPTH_SCALE = 5000.0
_SUBFRAMES = 8  # renders a blurred frame averages over its exposure


def render_handheld_sequence(
    root: Path, motion: str, frames: int = 120, seed: int = 0, camera: Intrinsics = HANDHELD_CAMERA
) -> Path:
    """Render ``frames`` frames of ``motion`` (one of ``HANDHELD_MOTIONS``) into ``root``; a folder
    that already holds this exact sequence (``sequence.txt`` matches) is kept as it is."""
    if motion not in HANDHELD_MOTIONS:
        raise ValueError(f"motion must be one of {HANDHELD_MOTIONS}, not {motion!r}")
    size = f"{camera.width}x{camera.height}"
    exposure = HANDHELD_EXPOSURE.get(motion, 0.0)
    blur = f", exposure {exposure} frames" if exposure else ""
    stamp = f"room seed {seed}, {motion}, {frames} frames, camera {camera.K.ravel().tolist()} {size}{blur}\n"
    if (root / "sequence.txt").is_file() and (root / "sequence.txt").read_text() == stamp:
        return root
    scene = RoomScene(seed)
    if exposure:  # each frame at the middle of its exposure, its image the mean of renders across it
        S = _SUBFRAMES
        dense = handheld_trajectory(frames * S + S, motion, seed, HANDHELD_FPS * S)
        mids = [k * S + S // 2 for k in range(frames)]
        poses = [dense[m] for m in mids]
        offsets = np.unique(np.rint((np.arange(S) / (S - 1) - 0.5) * exposure * S).astype(int))
    else:
        poses = handheld_trajectory(frames, motion, seed, HANDHELD_FPS)

    def views() -> Iterator[tuple[NDArray[np.uint8], NDArray[np.floating]]]:
        for k, T_w_c in enumerate(poses):
            if exposure:  # the middle's render gives the depth, and its image joins the mean
                renders = {int(j): scene.render(camera, dense[mids[k] + j]) for j in sorted({0, *offsets})}
                grey = np.mean([renders[int(j)][0].astype(np.float32) for j in offsets], axis=0).round()
                yield grey.astype(np.uint8), renders[0][1]
            else:
                yield scene.render(camera, T_w_c)

    return write_tum_sequence(root, views(), poses, HANDHELD_FPS, camera, _DEPTH_SCALE, stamp)


def write_tum_sequence(root: Path, views: Iterable[tuple[NDArray[np.uint8], NDArray[np.floating]]],
                       poses: list[NDArray[np.float64]], fps: float, camera: Intrinsics, depth_scale: float,
                       stamp: str) -> Path:  # fmt: skip
    """Rendered (grey image, depth in metres) ``views`` at ``poses`` (camera-to-world) written as a TUM RGB-D
    folder: ``rgb/``, ``depth/`` (16-bit PNG, metres × ``depth_scale``; no depth: 0), the lists, the ground
    truth, ``camera.txt`` (naming ``depth_scale``) and ``sequence.txt`` (``stamp``, written last: a folder
    interrupted before it is rendered again)."""
    for sub in ("rgb", "depth"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    names = []
    for k, (grey, depth) in enumerate(views):
        name = f"{k / fps:.6f}.png"
        metres = np.where(np.isfinite(depth), depth, 0.0)
        cv2.imwrite(str(root / "rgb" / name), grey)
        cv2.imwrite(str(root / "depth" / name), np.clip(np.rint(metres * depth_scale), 0, 65535).astype(np.uint16))
        names.append(name)
    for sub in ("rgb", "depth"):
        rows = "".join(f"{k / fps:.6f} {sub}/{name}\n" for k, name in enumerate(names))
        (root / f"{sub}.txt").write_text(f"# timestamp filename\n{rows}")
    entries = [PoseEntry(k, T, k / fps) for k, T in enumerate(poses)]
    write_trajectory(root / "groundtruth.txt", entries, TrajectoryFormat.TUM)
    (root / "camera.txt").write_text(
        f"# synthetic pinhole camera, no distortion\nfx {camera.fx}\nfy {camera.fy}\ncx {camera.cx}\ncy {camera.cy}\n"
        f"depth_scale {depth_scale:g}  # depth PNG: metres = value / depth_scale\n"
    )
    (root / "sequence.txt").write_text(stamp)
    return root
