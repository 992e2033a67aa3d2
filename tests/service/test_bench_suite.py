"""``dfvo bench suite`` on the shortest shared sequence: every depth kind it supports in every mode."""

from __future__ import annotations

import json

import pytest

from service.cli import main
from tests.conftest import SHARED_DATA, shared


@pytest.mark.shared_data
def test_suite_rows_and_the_auto_check(capsys: pytest.CaptureFixture[str]) -> None:
    shared("euroc/v1_01_easy_static_f00-29")
    assert main(["bench", "suite", "--data", str(SHARED_DATA), "--only", "euroc", "--json"]) == 0
    out = capsys.readouterr()
    assert out.err.startswith("machine: ")
    report = json.loads(out.out)
    rows = report["rows"]
    assert {(r["depth"], r["mode"]) for r in rows} == {
        (d, m) for d in ("model", "none") for m in ("auto", "essential", "pnp")
    }
    for r in rows:  # a drone standing still: almost every frame is no motion, and the path is ~0
        assert r["frames"] == 30 and r["methods"]["no_motion"] >= 20 and r["ate_6dof_m"] < 0.01
        assert r["ate_6dof_pct"] is None  # no path to take a share of
    assert {(c["sequence"], c["depth"]) for c in report["auto_vs_fixed"]} == {
        ("euroc/v1_01_easy_static_f00-29", "model"), ("euroc/v1_01_easy_static_f00-29", "none")
    }
    assert "machine" in report and report["skipped"] == []
