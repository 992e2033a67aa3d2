"""The offline runner's overlap: images read ahead on a thread, depth and flow measured ahead on
another, with the same results as measuring in line."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from dfvo_core import Frame, Intrinsics, VisualOdometry
from dfvo_core.frames import PreparedFrame
from dfvo_core.sources import DisFlow
from dfvo_core.synthetic import StreetScene, street_trajectory
from dfvo_core.types import FlowPair
from models.measure import AheadMeasurer, InThreadMeasurer
from service.runner import measured_results, read_ahead


def test_read_ahead_keeps_order_raises_in_place_and_stops() -> None:
    def items() -> Iterator[Frame]:
        for k in range(5):
            if k == 3:
                raise ValueError("frame 3 is corrupt")
            yield Frame(k, np.zeros((4, 4), np.uint8))

    got = []
    with pytest.raises(ValueError, match="frame 3 is corrupt"):
        for frame in read_ahead(items(), 2):
            got.append(frame.index)
    assert got == [0, 1, 2]  # everything before the error, in order
    produced = []

    def endless() -> Iterator[Frame]:
        k = 0
        while True:
            produced.append(k)
            yield Frame(k, np.zeros((4, 4), np.uint8))
            k += 1

    for frame in read_ahead(endless(), 2):
        if frame.index == 4:
            break
    time.sleep(0.5)
    assert len(produced) <= 4 + 2 + 2  # the producer stopped: at most its queue's depth ahead
    assert not [t for t in threading.enumerate() if t.name == "dfvo-read" and t.is_alive()]


def test_measuring_ahead_gives_the_same_poses() -> None:
    cam = Intrinsics(370.0, 370.0, 319.5, 95.5, 640, 192)
    scene = StreetScene(seed=8)
    renders = [scene.render(cam, T) for T in street_trajectory(8, seed=8)]

    class Depth:
        name = "exact"

        def depth(self, frame: object) -> np.ndarray:
            return renders[frame.index][1]  # type: ignore[attr-defined]

    def run(ahead: bool) -> list[np.ndarray]:
        vo = VisualOdometry(cam, DisFlow(), Depth())
        inner = InThreadMeasurer(vo.depth_source, vo.flow_source)
        measurer = AheadMeasurer(inner) if ahead else inner
        frames = (Frame(k, grey) for k, (grey, _) in enumerate(renders))
        try:
            return [r.T_w_cur for r in measured_results(vo, read_ahead(frames, 2), measurer)]
        finally:
            measurer.close()

    assert all(np.array_equal(a, b) for a, b in zip(run(False), run(True), strict=True))


def test_measuring_ahead_runs_depth_beside_flow_and_reports_a_lane_s_failure() -> None:
    """Depth and flow of a frame run on two threads at once; a failing lane fails that frame's future
    (the other frames still measure), with the lane's own error."""
    both_running = threading.Barrier(2, timeout=5)  # only passes when depth and flow run at the same time
    image = np.zeros((16, 16), np.uint8)

    class Depth:
        name = "slow"

        def depth(self, frame: object) -> np.ndarray:
            both_running.wait()
            if frame.index == 1:  # type: ignore[attr-defined]
                raise RuntimeError("depth network failed on frame 1")
            return np.ones((16, 16), np.float32)

    class Flow:
        name = "slow"

        def flow_pair(self, a: np.ndarray, b: np.ndarray) -> FlowPair:
            both_running.wait()
            return FlowPair(np.ones((16, 16, 2), np.float32), np.zeros((16, 16, 2), np.float32))

    measurer = AheadMeasurer(InThreadMeasurer(Depth(), Flow()))
    try:
        cam = Intrinsics(10.0, 10.0, 8.0, 8.0, 16, 16)
        frames = [PreparedFrame(k, 0.0, image, image, None, None, cam, cam) for k in range(3)]
        futures = [measurer.submit("s", f, image) for f in frames]
        first = futures[0].result(timeout=10)
        assert first.flow is not None and first.flow.forward_hw2[0, 0, 0] == 1.0 and first.depth_hw is not None
        assert set(first.timings_ms) == {"depth", "flow"}
        with pytest.raises(RuntimeError, match="depth network failed on frame 1"):
            futures[1].result(timeout=10)
        assert futures[2].result(timeout=10).depth_hw is not None
    finally:
        measurer.close()
