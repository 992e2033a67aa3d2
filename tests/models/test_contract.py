from pathlib import Path

import pytest

from models.contract import ContractError, ModelContract, ModelKind
from models.runtime import Engine, RuntimeOptions, exact_engine, open_model
from tests.models.conftest import contract_json, depth_model, flow_pair_model, save


def test_good_models_load(tiny_models: dict[str, Path]) -> None:
    runner = open_model(tiny_models["depth"], RuntimeOptions(engine=Engine.ONNXRUNTIME))
    assert (
        runner.contract.kind is ModelKind.DEPTH and runner.input_names == ["image"] and runner.backend == "onnxruntime"
    )
    assert open_model(tiny_models["flow_features"]).contract.flow is not None
    # the exact path's engine: OpenVINO (FP32) on CPU when it is installed, else ONNX Runtime
    expected = "openvino-f32" if exact_engine() is Engine.OPENVINO else "onnxruntime"
    assert open_model(tiny_models["depth"]).backend == expected


def test_exact_engine_choice(monkeypatch: pytest.MonkeyPatch) -> None:
    assert exact_engine(RuntimeOptions(engine=Engine.ONNXRUNTIME)) is Engine.ONNXRUNTIME
    assert exact_engine(RuntimeOptions(engine=Engine.OPENVINO)) is Engine.OPENVINO
    monkeypatch.setenv("DFVO_EXACT_ENGINE", "onnxruntime")
    assert RuntimeOptions().engine is Engine.ONNXRUNTIME
    monkeypatch.setenv("DFVO_EXACT_ENGINE", "tensorflow")
    with pytest.raises(ValueError, match="DFVO_EXACT_ENGINE='tensorflow': use one of auto, onnxruntime, openvino"):
        RuntimeOptions()


def test_openvino_shared_outputs_stay_valid(tiny_models: dict[str, Path]) -> None:
    """Outputs handed out without a copy are not overwritten by later calls."""
    pytest.importorskip("openvino", reason="needs the 'fast' extra")
    import numpy as np

    runner = open_model(tiny_models["depth"], RuntimeOptions(engine=Engine.OPENVINO))
    runner._SHARE_OUTPUTS_BYTES = 0  # type: ignore[attr-defined]  # this small model's outputs, shared too
    x = np.random.default_rng(0).random((1, 3, 32, 64), dtype=np.float32)
    first = runner.run({"image": x})[0]
    kept = first.copy()
    for k in range(3):
        runner.run({"image": x * (k + 2)})
    assert np.array_equal(first, kept)


def test_sidecar_contract(tmp_path: Path) -> None:
    path = save(depth_model(), tmp_path / "d.onnx", None)
    with pytest.raises(ContractError, match=r"no 'dfvo\.contract' metadata"):
        open_model(path)
    (tmp_path / "d.onnx.json").write_text(contract_json())
    assert open_model(path).contract.name == "tiny"


@pytest.mark.parametrize(
    ("contract", "field"),
    [
        (contract_json(kind="spaghetti"), "kind"),
        (contract_json(depth=None), "contract"),  # a depth model without its depth section
        (contract_json(licence=""), "licence"),
        (contract_json(depth={"output": "sigmoid_disparity", "min_depth_m": 5, "max_depth_m": 1}), "depth"),
        (contract_json(input={"width": 64}), "input"),
        (contract_json(input={"width": 128, "height": 32}), r"input\.width"),  # the graph takes 64x32
        (contract_json(contract_version=7), "contract"),
        (  # a decoder that takes feature tensor 3 of a features graph that makes one
            contract_json(kind="flow_decoder", depth=None, input={},
                          flow={"output_stride": 2, "num_feature_tensors": 1, "first_inputs": [3]}),
            "first_inputs",
        ),
        ("{not json", "not JSON"),
    ],
)
def test_broken_contracts_name_the_field(tmp_path: Path, contract: str, field: str) -> None:
    path = save(depth_model(), tmp_path / "bad.onnx", contract)
    with pytest.raises(ContractError, match=field):
        open_model(path)


def test_graph_must_match_its_kind(tmp_path: Path) -> None:
    path = save(flow_pair_model(0, 0), tmp_path / "f.onnx", contract_json())  # a flow graph claiming depth
    with pytest.raises(ContractError, match="'kind' is wrong"):
        open_model(path)
    with pytest.raises(ContractError, match="no such model"):
        open_model(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"junk")
    with pytest.raises(ContractError, match="cannot load"):
        open_model(tmp_path / "junk.onnx")


def test_contract_json_round_trip() -> None:
    c = ModelContract.from_json(contract_json())
    assert ModelContract.from_json(c.to_json()) == c


def test_providers_default_to_cuda_then_cpu_and_follow_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    from models.runtime import RuntimeOptions

    assert RuntimeOptions().providers == ("CUDAExecutionProvider", "CPUExecutionProvider")
    monkeypatch.setenv("DFVO_PROVIDERS", "CPUExecutionProvider")
    assert RuntimeOptions().providers == ("CPUExecutionProvider",)
