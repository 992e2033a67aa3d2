import itertools
from pathlib import Path

import numpy as np
import pytest

from dfvo_core import Intrinsics
from dfvo_core.frames import FramePreparer
from models.sources import OnnxDepth, OnnxFlow, network_size, resize_align_corners


def test_network_size_follows_the_reference_rule() -> None:
    assert network_size(192, 640) == (192, 640)
    assert network_size(370, 1226) == (384, 1248)


def test_resize_align_corners_maps_corners_exactly() -> None:
    img = np.arange(12, dtype=np.float32).reshape(3, 4)
    out = resize_align_corners(img, 7, 5)
    assert out[0, 0] == 0 and out[-1, -1] == 11 and out[0, -1] == 3 and out[-1, 0] == 8
    assert out[2, 3] == pytest.approx(img.mean())


def test_depth_from_sigmoid_disparity(tiny_models: dict[str, Path]) -> None:
    prep = FramePreparer(Intrinsics(50, 50, 31.5, 15.5, 64, 32), (64, 32))
    frame = prep.prepare(__import__("dfvo_core").Frame(0, np.full((32, 64), 0, np.uint8)))
    depth = OnnxDepth(tiny_models["depth"]).depth(frame)
    assert depth is not None and depth.shape == (32, 64)
    # σ(0) = 0.5 → 1 / (0.01 + 9.99·0.5)
    assert np.allclose(depth, 1.0 / (0.01 + 9.99 * 0.5), rtol=1e-5)


def test_camera_aware_depth_rescales_by_the_focal_length(tiny_models: dict[str, Path], tmp_path: Path) -> None:
    """A contract with ``focal_ratio`` (fx / width of the camera its metres refer to): the same picture
    through a lens twice as long is twice as far; through the canonical lens, unchanged."""
    from dfvo_core import Frame
    from tests.models.conftest import contract_json, depth_model, save

    depth = {"output": "sigmoid_disparity", "min_depth_m": 0.1, "max_depth_m": 100.0, "focal_ratio": 0.5}
    aware = OnnxDepth(save(depth_model(), tmp_path / "aware.onnx", contract_json(depth=depth)))
    plain = OnnxDepth(tiny_models["depth"])
    image = np.full((32, 64), 0, np.uint8)
    for fx, expected in ((32.0, 1.0), (64.0, 2.0), (16.0, 0.5)):  # fx / width: 0.5 (canonical), 1.0, 0.25
        frame = FramePreparer(Intrinsics(fx, fx, 31.5, 15.5, 64, 32), (64, 32)).prepare(Frame(0, image))
        a, b = aware.depth(frame), plain.depth(frame)
        assert a is not None and b is not None and np.allclose(a, expected * b, rtol=1e-6)


def test_canonical_focal_length_resizes_the_input(tiny_models: dict[str, Path], tmp_path: Path) -> None:
    """A contract with ``canonical_fx_px``: the image goes in at that focal length (a lens half as long is
    fed at twice the size), the depth comes back as metres, and where the feed size had to snap to
    multiples of 32 the depth follows the lens the network really saw."""
    from dfvo_core import Frame
    from models.contract import ContractError, DepthSpec
    from models.sources import _to_tensor, disparity_to_depth
    from tests.models.conftest import contract_json, depth_model, save

    depth = {"output": "sigmoid_disparity", "min_depth_m": 0.1, "max_depth_m": 100.0, "canonical_fx_px": 64.0}
    dynamic = depth_model(h="height", w="width")
    aware = OnnxDepth(save(dynamic, tmp_path / "canonical.onnx", contract_json(depth=depth, input={"resize": "area"})))
    plain = OnnxDepth(save(dynamic, tmp_path / "plain.onnx", contract_json(input={"resize": "area"})))
    image = np.random.default_rng(0).integers(0, 256, (32, 64), dtype=np.uint8)  # textured: sizes differ
    # fx → (feed height, width), and the lens the network saw over the canonical one: 128 px fed at half
    # width but (32 px at least) full height is √(64 · 128) px
    for fx, shape, lens in ((64.0, (32, 64), 1.0), (32.0, (64, 128), 1.0), (128.0, (32, 32), np.sqrt(2.0))):
        frame = FramePreparer(Intrinsics(fx, fx, 31.5, 15.5, 64, 32), (64, 32)).prepare(Frame(0, image))
        got = aware.depth(frame)
        assert got is not None and got.shape == shape
        feed = _to_tensor(frame.image_work, plain.contract.input, shape[1], shape[0])
        assert plain.contract.depth is not None
        expected = disparity_to_depth(plain.runner.run({"image": feed})[0][0, 0], plain.contract.depth) * lens
        np.testing.assert_allclose(got, expected, rtol=1e-5)
    with pytest.raises(ValueError, match="exclude each other"):
        DepthSpec.model_validate(depth | {"focal_ratio": 0.5})
    with pytest.raises(ContractError, match="any input size"):
        OnnxDepth(save(depth_model(), tmp_path / "fixed.onnx", contract_json(depth=depth)))


def test_flow_pair_scales_to_working_pixels(tiny_models: dict[str, Path]) -> None:
    flow = OnnxFlow(tiny_models["flow_pair"])
    img = np.zeros((64, 96, 3), np.uint8)
    pair = flow.flow_pair(img, img)
    assert pair.forward_hw2.shape == (64, 96, 2)
    # half-resolution (1.5, −0.5) is (3, −1) working pixels
    assert np.allclose(pair.forward_hw2[..., 0], 3.0) and np.allclose(pair.forward_hw2[..., 1], -1.0)


def test_features_are_computed_once_per_frame(tiny_models: dict[str, Path]) -> None:
    flow = OnnxFlow(tiny_models["flow_features"])
    frames = [np.full((64, 96), 10 * k, np.uint8) for k in range(4)]
    for a, b in itertools.pairwise(frames):
        pair = flow.flow_pair(a, b)
        # decoder: mean(first) − mean(second) in [0,1] units, ×2 to working pixels; backward has the other sign
        expected = 2 * (float(a[0, 0]) - float(b[0, 0])) / 255.0
        assert np.allclose(pair.forward_hw2[..., 0], expected, atol=1e-6)
        assert np.allclose(pair.backward_hw2[..., 0], -expected, atol=1e-6)
    assert flow.feature_runs == 4  # not 6 (or 12 for a batch-2 pair network)
    assert len(flow._cache) == 1  # only the latest image: the others have served both their pairs


def test_wrong_kinds_are_refused(tiny_models: dict[str, Path]) -> None:
    from models.contract import ContractError

    with pytest.raises(ContractError, match="need depth"):
        OnnxDepth(tiny_models["flow_pair"])
    with pytest.raises(ContractError, match="need a flow model"):
        OnnxFlow(tiny_models["depth"])
