import numpy as np
import pytest

from dfvo_core import Frame, InvalidInputError, OdometryState, StateError, TrackingMethod, VisualOdometry
from dfvo_core.sources import DisFlow, SensorDepth
from tests.conftest import CAMERA, SyntheticSequence


def frames(street: SyntheticSequence) -> list[Frame]:
    return [
        Frame(k, img, float(k), depth_m=d) for k, (img, d) in enumerate(zip(street.images, street.depths, strict=True))
    ]


def test_end_to_end_on_rendered_images(street: SyntheticSequence) -> None:
    vo = VisualOdometry(CAMERA, DisFlow(), SensorDepth())
    results = list(vo.run(frames(street)))
    # exact depth: E+scale and PnP compete on every frame, and every frame is measured in metres
    assert all(r.metric and r.method is not TrackingMethod.CONSTANT_MOTION for r in results[1:])
    assert all(r.reason is not None and r.reason.startswith(f"{r.method}: ") for r in results)
    gt = np.linalg.inv(street.poses[0]) @ street.poses[-1]
    assert np.linalg.norm(results[-1].T_w_cur[:3, 3] - gt[:3, 3]) < 0.05  # 7 m of real DIS flow
    assert {"prepare", "depth", "flow", "select", "essential"} <= set(results[2].timings_ms)


def test_resume_from_serialised_state_gives_the_same_trajectory(street: SyntheticSequence) -> None:
    vo = VisualOdometry(CAMERA, DisFlow(), SensorDepth())
    seq = frames(street)
    straight = list(vo.run(seq))
    state = OdometryState()
    resumed = []
    for f in seq:
        state = OdometryState.from_bytes(state.to_bytes())  # as a service would between requests
        state, r = vo.process(state, f)
        resumed.append(r)
    for a, b in zip(straight, resumed, strict=True):
        assert np.array_equal(a.T_w_cur, b.T_w_cur)
    with pytest.raises(StateError):
        OdometryState.from_bytes(b"DFVO-STATE" + b"\x01" + b"\xff" * 20)


def test_checkpoint_written_in_two_segments_decodes_to_the_same_state(street: SyntheticSequence) -> None:
    """A service stores a frame's image and depth while it tracks, then appends the rest."""
    from dfvo_core.state import encode_arrays

    vo = VisualOdometry(CAMERA, DisFlow(), SensorDepth())
    seq = frames(street)
    state = OdometryState()
    for f in seq[:-1]:
        m = vo.measure(state, f)
        bulk = m.checkpoint_arrays()
        assert set(bulk) == {"image_ref_work", "depth_ref_hw"}
        state, _ = vo.track(state, m)
        rest = state.rest_bytes(bulk)
        assert rest is not None and len(rest) < 2000  # the arrays went first
        restored = OdometryState.from_bytes(encode_arrays({}, bulk) + rest)
        whole = OdometryState.from_bytes(state.to_bytes())
        assert restored.tracker.frame_index == whole.tracker.frame_index == f.index
        assert np.array_equal(restored.tracker.T_w_ref, whole.tracker.T_w_ref)
        assert np.array_equal(restored.image_ref_work, whole.image_ref_work)
        assert np.array_equal(restored.tracker.depth_ref_hw, whole.tracker.depth_ref_hw)
    # the two-segment path gives the frame the same pose as process()
    _, straight = vo.process(state, seq[-1])
    m = vo.measure(state, seq[-1])
    _, split = vo.track(state, m)
    assert np.array_equal(straight.T_w_cur, split.T_w_cur)
    # arrays the state does not hold as they are (a copy, or one it never had): encode it whole
    copied = {"image_ref_work": np.array(state.image_ref_work)}
    assert state.rest_bytes(copied) is None
    assert state.rest_bytes({"other": np.zeros(3)}) is None
    blob = encode_arrays({}, m.checkpoint_arrays()) + state.to_bytes()
    with pytest.raises(StateError, match="trailing"):
        OdometryState.from_bytes(blob + b"junk")
    with pytest.raises(StateError, match="cut short"):
        OdometryState.from_bytes(blob[:-10])


def test_frames_are_validated(street: SyntheticSequence) -> None:
    vo = VisualOdometry(CAMERA, DisFlow())
    state = OdometryState()
    with pytest.raises(InvalidInputError, match="640x192"):
        vo.process(state, Frame(0, np.zeros((100, 100), np.uint8)))
    with pytest.raises(InvalidInputError, match="uint8"):
        vo.process(state, Frame(0, np.zeros((192, 640), np.float32)))
    with pytest.raises(InvalidInputError, match="non-empty"):
        vo.process(state, Frame(0, np.zeros((0,), np.uint8)))
    state, _ = vo.process(state, Frame(3, street.images[0]))
    with pytest.raises(InvalidInputError, match="does not follow"):
        vo.process(state, Frame(2, street.images[1]))
