"""The offline runner's overlap: images read ahead on a thread, depth and flow measured ahead on
another, with the same results as measuring in line."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from dfvo_core import Frame, Intrinsics, VisualOdometry
from dfvo_core.sources import DisFlow
from dfvo_core.synthetic import StreetScene, street_trajectory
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
