"""INT8 variants: quantisation of the DF-VO networks, the contract they carry, and which path a
precision request takes on which CPU."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from dfvo_core import Frame, Intrinsics
from dfvo_core.frames import FramePreparer
from models.contract import ContractError
from models.quantize import int8_variant, quantize, read_contract, synthetic_calibration
from models.runtime import Precision, RuntimeOptions, open_model, resolve_precision
from models.sources import OnnxDepth, OnnxFlow

torch = pytest.importorskip("torch", reason="exporting the DF-VO networks needs the torch extra")


@pytest.fixture
def int8_everywhere(monkeypatch: pytest.MonkeyPatch) -> None:
    """A CPU with fast INT8 and no BF16, whatever this one has."""
    import models.runtime as runtime

    monkeypatch.setattr(runtime, "fast_path_support", lambda: (False, "no BF16 (test)"))
    monkeypatch.setattr(runtime, "int8_path_support", lambda: (True, "INT8 (test)"))
    monkeypatch.setattr(runtime, "int8_gains_nothing", lambda: None)


@pytest.fixture(scope="module")
def dfvo_networks(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The DF-VO architectures (random weights) at 128×64, exported and quantised on the renders."""
    from models.export.liteflownet import LiteFlowNet
    from models.export.monodepth2 import Monodepth2
    from models.export.onnx_export import export_depth, export_flow

    folder = tmp_path_factory.mktemp("dfvo")
    torch.manual_seed(0)
    depth = export_depth(Monodepth2().eval(), folder, 128, 64, 5.4, "test", {})
    features, decoder = export_flow(LiteFlowNet().eval(), folder, 128, 64, "test", {})
    images = synthetic_calibration(128, 64, n=10)
    reports = {name: quantize(path, images, "renders (test)", tolerance=1.0) for name, path in
               (("depth", depth), ("flow", features))}  # fmt: skip
    assert reports["depth"].files == (int8_variant(depth),)
    assert reports["flow"].files == (int8_variant(features), int8_variant(decoder))
    assert reports["flow"].fp32_convs == (0, 0)  # tolerance 1.0: everything quantised, no search
    return {"depth": depth, "features": features, "decoder": decoder}


def _frames() -> tuple[np.ndarray, np.ndarray]:
    images = synthetic_calibration(128, 64, n=14, seed=3)  # not the calibration set's seed
    return images[12], images[13]


def test_int8_variants_carry_their_precision_and_calibration(dfvo_networks: dict[str, Path]) -> None:
    for name in ("depth", "features", "decoder"):
        exact, int8 = read_contract(dfvo_networks[name]), read_contract(int8_variant(dfvo_networks[name]))
        assert (exact.precision, int8.precision) == ("fp32", "int8")
        assert int8.provenance["calibration"].startswith("renders (test) (6 images, 128x64)")
        assert int8.provenance["quantised_from"] == dfvo_networks[name].name
        assert int8.provenance["fp32_convolutions"] == "0"
    features = read_contract(int8_variant(dfvo_networks["features"]))
    assert features.flow is not None and features.flow.decoder_file == "flow_decoder_128x64.int8.onnx"


def test_int8_networks_stay_close_to_exact(dfvo_networks: dict[str, Path], int8_everywhere: None) -> None:
    a, b = _frames()
    exact_flow = OnnxFlow(dfvo_networks["features"]).flow_pair(a, b)
    int8 = OnnxFlow(dfvo_networks["features"], RuntimeOptions(Precision.INT8))
    assert int8.runner.backend.endswith("-int8") and int8.decoder is not None
    assert int8.decoder.backend.endswith("-int8")
    got = int8.flow_pair(a, b)
    for g, w in ((got.forward_hw2, exact_flow.forward_hw2), (got.backward_hw2, exact_flow.backward_hw2)):
        diff = float(np.linalg.norm(g - w, axis=2).mean())
        assert diff <= 0.1 * float(np.linalg.norm(w, axis=2).mean()) + 1e-3
        assert not np.array_equal(g, w)  # it is another computation, not the FP32 graph again
    frame = FramePreparer(Intrinsics(100.0, 100.0, 63.5, 31.5, 128, 64), (128, 64)).prepare(Frame(0, b))
    d_exact = OnnxDepth(dfvo_networks["depth"]).depth(frame)
    d_int8 = OnnxDepth(dfvo_networks["depth"], RuntimeOptions(Precision.FAST)).depth(frame)
    assert d_exact is not None and d_int8 is not None
    assert float(np.abs(d_int8 - d_exact).mean() / np.abs(d_exact).mean()) <= 0.05


def test_fast_takes_bf16_else_int8_else_exact(
    tiny_models: dict[str, Path], int8_everywhere: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    import models.runtime as runtime

    assert resolve_precision("fast")[0] is Precision.INT8
    assert resolve_precision("auto")[0] is Precision.INT8
    assert resolve_precision("exact")[0] is Precision.EXACT
    with pytest.raises(ContractError, match="BF16 path requested but unavailable"):
        resolve_precision("bf16")
    # a model without an INT8 variant: fast runs it exact and says so; int8 refuses, naming the fix
    runner = open_model(tiny_models["depth"], RuntimeOptions(Precision.FAST))
    assert runner.backend.endswith("(exact: no INT8 variant)")
    with pytest.raises(ContractError, match=r"no INT8 variant.*dfvo models quantize"):
        open_model(tiny_models["depth"], RuntimeOptions(Precision.INT8))
    monkeypatch.setattr(runtime, "fast_path_support", lambda: (True, "BF16 (test)"))
    assert resolve_precision("fast")[0] is Precision.BF16
    monkeypatch.setattr(runtime, "fast_path_support", lambda: (False, "no BF16 (test)"))
    monkeypatch.setattr(runtime, "int8_path_support", lambda: (False, "no fast INT8 (test)"))
    resolved, why = resolve_precision("fast")
    assert resolved is Precision.EXACT and "no fast INT8" in why
    assert open_model(tiny_models["depth"], RuntimeOptions(Precision.FAST)).backend.endswith(
        "(exact: no fast path on this CPU)"
    )
    with pytest.raises(ContractError, match="INT8 path requested but unavailable"):
        resolve_precision("int8")


def test_a_file_named_int8_must_say_so(tiny_models: dict[str, Path], tmp_path: Path) -> None:
    fake = tmp_path / "depth.int8.onnx"
    fake.write_bytes(tiny_models["depth"].read_bytes())  # an FP32 contract under an INT8 name
    with pytest.raises(ContractError, match="contract field 'precision' is wrong"):
        open_model(fake)


def _conv_depth_model(path: Path) -> Path:
    """A depth model of three random 3×3 convolutions (ReLU between, sigmoid out) at 64×32."""
    from onnx import TensorProto, helper, numpy_helper

    from tests.models.conftest import _model, contract_json, save

    rng = np.random.default_rng(4)
    channels = [3, 8, 8, 1]
    nodes, inits, last = [], [], "image"
    for k in range(3):
        w = rng.normal(0, 0.5, (channels[k + 1], channels[k], 3, 3)).astype(np.float32)
        inits.append(numpy_helper.from_array(w, f"W{k}"))
        nodes.append(helper.make_node("Conv", [last, f"W{k}"], [f"c{k}"], pads=[1, 1, 1, 1], name=f"conv{k}"))
        last = f"c{k}"
        if k < 2:
            nodes.append(helper.make_node("Relu", [last], [f"r{k}"]))
            last = f"r{k}"
    nodes.append(helper.make_node("Sigmoid", [last], ["disparity"]))
    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, 32, 64])
    y = helper.make_tensor_value_info("disparity", TensorProto.FLOAT, [1, 1, 32, 64])
    return save(_model(nodes, [x], [y], inits), path, contract_json())


def test_mixed_precision_search_keeps_convolutions_fp32_until_the_tolerance(tmp_path: Path) -> None:
    """An impossible tolerance makes the search measure each convolution and keep the worst FP32; the
    best it found is written, and the contract records what it tried."""
    depth = _conv_depth_model(tmp_path / "depth.onnx")
    report = quantize(depth, synthetic_calibration(64, 32, n=8), "renders", tolerance=0.0)
    assert report.fp32_convs[0] > 0
    search = read_contract(int8_variant(depth)).provenance["int8_search"]
    tried = [float(part.split(": ")[1]) for part in search.split("; ")[1].split(", ")]
    assert len(tried) == 3  # 0, 1 and 2 of the three convolutions kept FP32
    assert report.relative_error[0] == pytest.approx(min(tried), abs=1e-4)
    assert report.relative_error[0] < tried[0]  # keeping the worst FP32 helped
    # a tolerance the fully quantised model meets: no convolution stays FP32
    assert quantize(depth, synthetic_calibration(64, 32, n=8), "renders", tolerance=1.0).fp32_convs == (0,)


def test_quantize_command_and_calibration_folders(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from models.export.monodepth2 import Monodepth2
    from models.export.onnx_export import export_depth
    from service.cli import main
    from service.cli.models import calibration_images

    torch.manual_seed(2)
    depth = export_depth(Monodepth2().eval(), tmp_path, 128, 64, 5.4, "test", {})
    calib = tmp_path / "calib"
    calib.mkdir()
    for k, image in enumerate(synthetic_calibration(160, 120, n=12)):  # 4:3 frames for a 2:1 network
        cv2.imwrite(str(calib / f"{k:04d}.png"), image)
    images, what = calibration_images([calib], 128, 64, frames=10, step=1)
    assert len(images) == 10 and images[0].shape == (64, 128, 3) and "10 images" in what
    monkeypatch.chdir(tmp_path)  # a relative model path, as a user types it
    assert main(["models", "quantize", depth.name, "--calib", str(calib), "--tolerance", "1"]) == 0
    assert "depth_128x64.int8.onnx: relative error" in capsys.readouterr().out
    assert not list(tmp_path.glob("sym_shape_infer_temp*"))  # ONNX Runtime's scratch files stay in a temp dir
    assert str(calib) in read_contract(int8_variant(depth)).provenance["calibration"]
    (calib / "0000.png").write_bytes(b"not a png")
    assert main(["models", "quantize", depth.name, "--calib", str(calib)]) == 2
    assert "cannot be read" in capsys.readouterr().err


def test_model_sets_ignore_int8_variants(tmp_path: Path, tiny_models: dict[str, Path]) -> None:
    from models.registry import model_sets

    folder = tmp_path / "sets" / "mine"
    folder.mkdir(parents=True)
    (folder / "depth.onnx").write_bytes(tiny_models["depth"].read_bytes())
    (folder / "depth.int8.onnx").write_bytes(tiny_models["depth"].read_bytes())
    assert model_sets(tmp_path / "sets")["mine"].depth == folder / "depth.onnx"


def test_shipped_int8_depth_is_described_and_close(int8_everywhere: None) -> None:
    from models.registry import KITTI_NC_DEPTH_FILE, ZOO_DIR

    exact_path = ZOO_DIR / KITTI_NC_DEPTH_FILE
    contract = read_contract(int8_variant(exact_path))
    assert contract.precision == "int8" and contract.licence == read_contract(exact_path).licence
    assert json.loads(contract.to_json())["provenance"]["quantised_from"] == KITTI_NC_DEPTH_FILE
    image = synthetic_calibration(640, 192, n=14, seed=5)[13]
    frame = FramePreparer(Intrinsics(370.0, 370.0, 319.5, 95.5, 640, 192), (640, 192)).prepare(Frame(0, image))
    d_exact = OnnxDepth(exact_path).depth(frame)
    d_int8 = OnnxDepth(exact_path, RuntimeOptions(Precision.FAST)).depth(frame)
    assert d_exact is not None and d_int8 is not None
    assert float(np.median(np.abs(d_int8 / d_exact - 1.0))) <= 0.1


def test_the_error_on_other_frames_and_where_the_time_goes(dfvo_networks: dict[str, Path]) -> None:
    from models.bench import op_profile
    from models.quantize import relative_error_on

    others = synthetic_calibration(128, 64, n=6, seed=21)
    err = relative_error_on(dfvo_networks["depth"], others)
    assert 0.0 < err < 0.05  # another computation, close to FP32
    with pytest.raises(ValueError, match="features"):
        relative_error_on(dfvo_networks["features"], others)
    pytest.importorskip("openvino", reason="the per-layer counters are OpenVINO's")
    exact = (dfvo_networks["depth"], dfvo_networks["features"])
    profile = op_profile(exact, (int8_variant(exact[0]), int8_variant(exact[1])), 128, 64)
    assert set(profile) == {"depth", "flow_features", "flow_decoder"}
    for paths in profile.values():
        assert set(paths) == {"exact", "int8"}
        assert all(v["convolution_ms"] > 0 and v["other_ms"] >= 0 for v in paths.values())
