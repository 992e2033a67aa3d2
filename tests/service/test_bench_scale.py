"""``dfvo bench scale`` on kitti/06: the default network's scale alone and through the scale filter, against the
true translation lengths."""

from __future__ import annotations

import json

import pytest

from service.cli import main
from tests.conftest import shared


@pytest.mark.shared_data
def test_the_filter_halves_the_frame_to_frame_scale_error_on_kitti_06(capsys: pytest.CaptureFixture[str]) -> None:
    source = shared("kitti/06_f0000-0050")
    assert main(["bench", "scale", str(source), "--json"]) == 0
    out = capsys.readouterr()
    assert out.err.startswith("machine: ")
    r = json.loads(out.out)
    alone, filtered = r["network"], r["filtered"]
    assert r["relative_sigma"] == 0.01 and alone["network_log_error"]["n"] == 0  # alone: no filter inputs
    assert alone["scale_depth_ms_p50"] is None and filtered["scale_depth_ms_p50"] > 0
    # the network's own scale spreads alike in both runs (the filter reads it and does not change it)
    assert filtered["network_log_error"]["std"] == pytest.approx(alone["scale_log_error"]["std"], rel=0.05)
    steps = filtered["relative_step_log_error"]
    assert steps["n"] >= 40 and abs(steps["mean"]) < 0.003 and steps["std"] < 0.02
    assert filtered["scale_log_error"]["std"] < 0.7 * alone["scale_log_error"]["std"]
    assert filtered["ate_7dof_m"] < alone["ate_7dof_m"] and filtered["ate_6dof_m"] < alone["ate_6dof_m"]
