"""The stored per-frame record: the tracker's evidence survives the compact form, and records written by
the previous layout (before the direction evidence) still read back."""

from __future__ import annotations

import numpy as np

from dfvo_core import FrameResult, ScaleSource, TrackingMethod, TrackingState
from service.api.store.base import _LAYOUTS, PoseRecord


def _result() -> FrameResult:
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.2, 0.3]
    return FrameResult(
        frame_index=7, timestamp=1.5, T_w_cur=T, T_ref_cur=T, method=TrackingMethod.ESSENTIAL_ROTATION,
        state=TrackingState.TRACKING, scale=None, scale_source=ScaleSource.PNP, num_correspondences=2000,
        num_pnp_inliers=1500, median_flow_px=3.5, t_sigma_deg=0.4, parallax_px=2.5, evidence_cost=1.25,
        reason="essential_rotation: cost pnp 1.40, essential 1.90, essential_rotation 1.25",
        timings_ms={"depth": 30.0, "flow": 25.5, "essential": 4.5},
    )  # fmt: skip


def test_the_evidence_round_trips_through_the_compact_record() -> None:
    record = PoseRecord.of_result("s1", _result())
    back = PoseRecord.from_compact("s1", record.to_compact()).result
    d = back["diagnostics"]
    assert back["method"] == "essential_rotation" and back["scale_source"] == "pnp"
    assert d["t_sigma_deg"] == 0.4 and d["parallax_px"] == 2.5 and d["evidence_cost"] == 1.25
    assert d["pnp_inliers"] == 1500 and d["reason"].startswith("essential_rotation: cost")
    assert back["pose"] == record.result["pose"]
    assert back["timings_ms"] == {"pipeline": 60.0}  # of the timings only the total is kept (the viewer's latency)


def test_a_record_before_the_pipeline_time_still_reads() -> None:
    T = np.eye(4)[:3].ravel().tolist()
    v3 = _LAYOUTS[3].pack(3, 4, 0.5, *T, *T, 0.8, 1.0, 10.0, 12.0, 0.5, 2.0, 1.1, 2000, 900, 880, 0, 600,
                          1, 1, 0, 1) + b"essential: GRIC E 10 < H 12"  # fmt: skip
    body = PoseRecord.from_compact("s1", v3).result
    assert body["diagnostics"]["evidence_cost"] == 1.1 and body["timings_ms"] == {}


def test_a_record_of_the_previous_layout_still_reads() -> None:
    T = np.eye(4)[:3].ravel().tolist()
    old = _LAYOUTS[2].pack(2, 3, 0.5, *T, *T, 0.8, 1.0, 10.0, 12.0, 2000, 900, 880, 0, 600,
                           3, 1, 0, 1) + b"GRIC prefers a homography"  # fmt: skip
    body = PoseRecord.from_compact("s1", old).result
    d = body["diagnostics"]
    assert body["frame_index"] == 3 and body["scale"] == 0.8 and d["gric_h"] == 12.0 and d["scale_inliers"] == 600
    assert body["method"] == "rotation_only"  # the method enum only grows at its end
    assert d["t_sigma_deg"] is None and d["evidence_cost"] is None and d["reason"] == "GRIC prefers a homography"


def test_the_local_maps_keyframe_and_revisions_round_trip_and_version_5_still_reads() -> None:
    from dataclasses import replace

    T_kf = np.eye(4)
    T_kf[:3, 3] = [1.0, 2.0, 3.0]
    r = replace(_result(), keyframe=True, revisions=((3, T_kf), (5, np.eye(4))))
    record = PoseRecord.of_result("s1", r)
    back = PoseRecord.from_compact("s1", record.to_compact()).result
    assert back["keyframe"] and [v["frame_index"] for v in back["revisions"]] == [3, 5]
    assert np.array_equal(np.array(back["revisions"][0]["T_w_c"]), T_kf)
    assert back["diagnostics"]["reason"].startswith("essential_rotation: cost")  # the text after the revisions
    T = np.eye(4)[:3].ravel().tolist()
    v5 = _LAYOUTS[5].pack(5, 4, 0.5, *T, *T, 0.8, 1.0, 10.0, 12.0, 0.5, 2.0, 1.1, 0.9, 1.6, 42.0, 2000, 900, 880,
                          0, 600, 1, 1, 0, 1) + b"essential: GRIC E 10 < H 12"  # fmt: skip
    body = PoseRecord.from_compact("s1", v5).result
    assert not body["keyframe"] and body["revisions"] == [] and body["diagnostics"]["reason"].startswith("essential")


def test_the_revisited_keyframe_round_trips_and_version_6_still_reads() -> None:
    from dataclasses import replace

    for revisited in (None, 12):
        r = replace(_result(), keyframe=True, revisions=((3, np.eye(4)),), revisited_keyframe=revisited)
        back = PoseRecord.from_compact("s1", PoseRecord.of_result("s1", r).to_compact()).result
        assert back["diagnostics"]["revisited_keyframe"] == revisited and back["keyframe"]
        assert [v["frame_index"] for v in back["revisions"]] == [3]
        assert back["diagnostics"]["reason"].startswith("essential_rotation: cost")
    T = np.eye(4)[:3].ravel().tolist()
    v6 = _LAYOUTS[6].pack(6, 4, 0.5, *T, *T, 0.8, 1.0, 10.0, 12.0, 0.5, 2.0, 1.1, 0.9, 1.6, 42.0, 2000, 900, 880,
                          0, 600, 1, 1, 0, 1, 1, 0) + b"essential: GRIC E 10 < H 12"  # fmt: skip
    body = PoseRecord.from_compact("s1", v6).result
    assert body["keyframe"] and body["revisions"] == [] and body["diagnostics"]["revisited_keyframe"] is None
    assert body["method"] == "essential" and body["diagnostics"]["reason"].startswith("essential")


def test_the_scale_filters_inputs_round_trip_and_version_7_still_reads() -> None:
    from dataclasses import replace

    r = replace(_result(), scale=1.19, scale_source=ScaleSource.DEPTH, scale_network=1.25, scale_relative=1.18)
    record = PoseRecord.of_result("s1", r)
    d = PoseRecord.from_compact("s1", record.to_compact()).result["diagnostics"]
    assert d["scale_network"] == 1.25 and d["scale_relative"] == 1.18
    assert record.result["diagnostics"]["scale_network"] == 1.25  # the answer carries them as well
    T = np.eye(4)[:3].ravel().tolist()
    v7 = _LAYOUTS[7].pack(7, 4, 0.5, *T, *T, 0.8, 1.0, 10.0, 12.0, 0.5, 2.0, 1.1, 0.9, 1.6, 42.0,
                          2000, 900, 880, 0, 600, 0, 1, 0, 3, 1, 0, -1) + b"essential: GRIC E 10 < H 12"  # fmt: skip
    old = PoseRecord.from_compact("s1", v7).result
    assert old["diagnostics"]["scale_network"] is None and old["diagnostics"]["scale_relative"] is None
    assert old["diagnostics"]["ground_height_m"] == 1.6 and old["timings_ms"] == {"pipeline": 42.0}
