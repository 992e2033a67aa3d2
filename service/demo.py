"""The main job's demo sequence: a synthetic stereo drive written as a KITTI odometry folder.

The repository cannot carry KITTI or TUM frames, so ``dfvo demo`` renders its own street scene with
exact poses (``dfvo_core.synthetic``), writes it exactly as KITTI lays a sequence out, and tracks it
through the service (``local_service``: the app on a loopback port) or, offline, through the same path as
``dfvo run`` (stereo depth + DIS flow).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from dfvo_core import Intrinsics
from dfvo_core.synthetic import StreetScene, street_trajectory
from service.io.trajectory import PoseEntry, TrajectoryFormat, write_trajectory

if TYPE_CHECKING:
    from service.api.settings import Settings
    from service.api.store import SessionStore

__all__ = ["DEMO_BASELINE_M", "DEMO_CAMERA", "local_service", "render_demo_sequence"]

DEMO_CAMERA = Intrinsics(610.0, 610.0, 415.5, 127.5, 832, 256)
DEMO_BASELINE_M = 0.54
DEMO_FPS = 10.0


def render_demo_sequence(root: Path, frames: int = 60, seed: int = 0) -> Path:
    """Write ``image_0/``, ``image_1/``, ``calib.txt``, ``times.txt`` and ``poses.txt`` under ``root``."""
    scene = StreetScene(seed)
    poses = street_trajectory(frames, step_m=0.9, seed=seed)
    for sub in ("image_0", "image_1"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    offset = np.eye(4)
    offset[0, 3] = DEMO_BASELINE_M
    for k, T_w_c in enumerate(poses):
        left, _ = scene.render(DEMO_CAMERA, T_w_c)
        right, _ = scene.render(DEMO_CAMERA, T_w_c @ offset)
        cv2.imwrite(str(root / "image_0" / f"{k:06d}.png"), left)
        cv2.imwrite(str(root / "image_1" / f"{k:06d}.png"), right)
    K = DEMO_CAMERA.K
    P0 = np.hstack([K, np.zeros((3, 1))])
    P1 = P0.copy()
    P1[0, 3] = -DEMO_CAMERA.fx * DEMO_BASELINE_M
    (root / "calib.txt").write_text(
        "".join(f"{name}: " + " ".join(f"{v:.12e}" for v in P.ravel()) + "\n" for name, P in (("P0", P0), ("P1", P1)))
    )
    (root / "times.txt").write_text("".join(f"{k / DEMO_FPS:.6e}\n" for k in range(frames)))
    write_trajectory(root / "poses.txt", [PoseEntry(float(k), T) for k, T in enumerate(poses)], TrajectoryFormat.KITTI)
    return root


@contextmanager
def local_service(
    host: str = "127.0.0.1", settings: Settings | None = None, store: SessionStore | None = None
) -> Iterator[tuple[str, str]]:
    """Run the service on a free loopback port in a background thread: ``(url, store backend)``.

    Uses ``store``, else Redis when ``DFVO_REDIS_URL`` is set, else the in-process store.
    """
    import socket
    import threading
    import time

    import uvicorn

    from service.api.app import create_app
    from service.api.settings import Settings

    settings = settings or Settings()
    with socket.socket() as s:
        s.bind((host, 0))
        port = int(s.getsockname()[1])
    config = uvicorn.Config(
        create_app(settings, store), host=host, port=port, log_level="warning", ws_per_message_deflate=False
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True, name="dfvo-demo-service")
    thread.start()
    deadline = time.time() + 30
    while not server.started:
        if time.time() > deadline or not thread.is_alive():
            raise RuntimeError("the demo service did not start")
        time.sleep(0.05)
    try:
        backend = store.backend if store is not None else "redis" if settings.redis_url else "memory"
        yield f"http://{host}:{port}", backend
    finally:
        server.should_exit = True
        thread.join(10)
