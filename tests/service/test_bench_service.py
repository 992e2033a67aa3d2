"""``dfvo bench service`` on RGB-D frames (depth images) with the local map: the service gives the
in-process poses over both transports and after a kill, and reports what the checkpoint costs."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.bench.service import bench_service
from service.io.handheld import render_handheld_sequence


@pytest.mark.slow
@pytest.mark.parametrize("map_enabled", [None, False], ids=["map-by-default", "no-map"])
def test_the_service_bench_streams_depth_images_with_the_map(
    tmp_path: Path, redis_url: str, monkeypatch: pytest.MonkeyPatch, map_enabled: bool | None
) -> None:
    root = render_handheld_sequence(tmp_path / "orbit", "orbit", frames=10)
    monkeypatch.setenv("DFVO_REDIS_URL", redis_url)
    report = bench_service(str(root), kill_after=4, map_enabled=map_enabled)
    assert report["depth"] == "image" and report["map"] is (map_enabled is None)  # on for depth images
    for transport in ("ws", "http"):
        assert report[transport]["max_position_diff_m"] == 0.0
        assert report[transport]["service_commit_ms_p50"] >= 0.0
    assert report["kill_restart"]["max_position_diff_vs_uninterrupted_m"] == 0.0
    assert report["kill_restart"]["resumed_from"] == 5
    # the map's kept keyframe images are stored beside the checkpoint, not in it
    assert (report["redis_kept_bytes"] > 0) is (map_enabled is None)
    assert (report["map_bytes_p50"] > 0) is (map_enabled is None)
    assert report["checkpoint_bytes_p50"] > report["map_bytes_p50"]
    assert report["checkpoint_written_bytes_mean"] < report["checkpoint_bytes_p50"] or map_enabled is False
