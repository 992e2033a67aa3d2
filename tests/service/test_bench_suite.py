"""``dfvo bench suite`` on the shortest shared sequence: every depth kind it supports in every mode."""

from __future__ import annotations

import json
from pathlib import Path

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


@pytest.mark.shared_data
def test_limits_report_on_a_tum_sequence(capsys: pytest.CaptureFixture[str]) -> None:
    root = shared("tum/fr1_xyz_f000-099")
    assert main(["bench", "limits", str(root), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert [s["shift_ms"] for s in r["gt_shift"]] == list(range(-40, 41, 10))
    assert all(0 < s["rpe_deg"] < 5 and 0 < s["rpe_mm"] < 50 for s in r["gt_shift"])
    assert 0 <= r["depth_offset_ms"]["median"] <= r["depth_offset_ms"]["max"] <= 20  # TUM's association bound
    for key in ("by_sharpness", "by_angular_speed", "by_depth_misregistration_deg"):
        keys = [t["key_median"] for t in r[key]]
        assert len(keys) == 3 and keys == sorted(keys)


def test_markdown_table_from_a_saved_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    def row(depth: str, mode: str, ate: float) -> dict[str, object]:
        return {"motion": "hand-held", "sequence": "synthetic/handheld-turn", "depth": depth, "mode": mode,
                "ate_6dof_m": ate, "ate_6dof_pct": 100 * ate / 0.4, "ate_7dof_m": ate / 2, "ate_7dof_pct": None,
                "rpe_m": 0.0002, "rpe_deg": 0.003, "ms_per_frame_p50": 90.0,
                "methods": {"initial": 1, "pnp": 119}}  # fmt: skip

    rows = [row("image", "auto", 0.0021), row("image", "essential", 0.034), row("image", "pnp", 0.0020),
            row("none", "auto", 0.03), row("none", "essential", 0.02), row("none", "pnp", 0.05)]  # fmt: skip
    saved = tmp_path / "suite.json"
    saved.write_text(json.dumps({"rows": rows, "skipped": [], "auto_vs_fixed": [], "synthetic_bound": []}))
    table = tmp_path / "table.md"
    assert main(["bench", "suite", "--from-json", str(saved), "--markdown", str(table)]) == 0
    lines = table.read_text().splitlines()
    assert len(lines) == 4 and lines[1].startswith("|---")
    assert "**0.0021 (0.5 %)** |" in lines[2] and "pnp 119" in lines[2] and "initial" not in lines[2]
    assert "none (7-DoF)" in lines[3] and "**0.0150** ✗" in lines[3]  # 7-DoF, and 0.015 > 1.05 × 0.010


@pytest.mark.shared_data
def test_suite_rows_with_several_seeds_and_one_depth_kind(capsys: pytest.CaptureFixture[str]) -> None:
    shared("euroc/v1_01_easy_static_f00-29")
    args = ["bench", "suite", "--data", str(SHARED_DATA), "--only", "euroc", "--depth", "none", "--seeds", "2"]
    assert main([*args, "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    assert {(r["depth"], r["mode"]) for r in rows} == {("none", m) for m in ("auto", "essential", "pnp")}
    for r in rows:
        assert r["seeds"] == [4869, 4870] and len(r["ate_6dof_m_per_seed"]) == 2
        lo, hi = sorted(r["ate_6dof_m_per_seed"])
        assert lo <= r["ate_6dof_m"] <= hi  # the median of the runs


@pytest.mark.shared_data
def test_suite_from_a_config_file_in_some_modes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """An A/B of a tracker change: every row starts from the file's configuration (here no-motion detection off,
    so the still drone's frames are measured instead of held), only the modes asked for."""
    shared("euroc/v1_01_easy_static_f00-29")
    config = tmp_path / "ab.toml"
    config.write_text("[tracking]\nno_motion_flow_px = 0.0\n")
    args = ["bench", "suite", "--data", str(SHARED_DATA), "--only", "euroc", "--depth", "none", "--modes", "auto"]
    assert main([*args, "--config", str(config), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert [(r["depth"], r["mode"]) for r in report["rows"]] == [("none", "auto")]
    assert "no_motion" not in report["rows"][0]["methods"]
    assert report["auto_vs_fixed"] == []  # nothing fixed to compare with
    with pytest.raises(SystemExit) as exc:
        main(["bench", "suite", "--data", str(SHARED_DATA), "--modes", "auto,sideways"])
    assert exc.value.code == 2 and "sideways" in capsys.readouterr().err


@pytest.mark.shared_data
def test_suite_reports_front_end_and_windowed_rows(capsys: pytest.CaptureFixture[str]) -> None:
    """--map: each row with depth twice, without and with the local map, and the comparison per row."""
    shared("euroc/v1_01_easy_static_f00-29")
    args = ["bench", "suite", "--data", str(SHARED_DATA), "--only", "euroc", "--depth", "model,none", "--modes",
            "auto", "--map", "--json"]  # fmt: skip
    assert main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert [(r["depth"], r["map"]) for r in report["rows"]] == [("model", False), ("model", True), ("none", False)]
    (w,) = report["windowed"]
    assert w["depth"] == "model" and w["keyframes"] >= 1
    assert w["front_end_ate_6dof_m"] == report["rows"][0]["ate_6dof_m"]
    assert w["map_ate_6dof_m"] == report["rows"][1]["ate_6dof_m"] and w["refined_ate_6dof_m"] >= 0
