"""Shared fixtures: synthetic scenes with exact depth and flow, and the location of ../shared/data."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from dfvo_core import FlowPair, Intrinsics
from dfvo_core.se3 import relative_se3
from dfvo_core.synthetic import StreetScene, exact_flow_pair, street_trajectory

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
CAMERA = Intrinsics(370.0, 368.0, 319.5, 95.5, 640, 192)


def shared(path: str) -> Path:
    """A path under ../shared/data, skipping the test with a clear message when it is absent."""
    p = SHARED_DATA / path
    if not p.exists():
        pytest.skip(f"needs ../shared/data/{path} (the shared data folder is not beside this checkout)")
    return p


@dataclass(frozen=True)
class SyntheticSequence:
    camera: Intrinsics
    poses: list[np.ndarray]  # T_w_c
    depths: list[np.ndarray]
    images: list[np.ndarray]

    def flow(self, k: int) -> FlowPair:
        """Exact flow between frames k-1 and k."""
        return exact_flow_pair(self.depths[k - 1], self.depths[k], self.camera.K, self.T_ref_cur(k))

    def T_ref_cur(self, k: int) -> np.ndarray:
        return relative_se3(self.poses[k - 1], self.poses[k])


@pytest.fixture(scope="session")
def street() -> SyntheticSequence:
    scene = StreetScene(seed=3)
    poses = street_trajectory(8, step_m=1.0, seed=3)
    rendered = [scene.render(CAMERA, T) for T in poses]
    return SyntheticSequence(CAMERA, poses, [d for _, d in rendered], [i for i, _ in rendered])
