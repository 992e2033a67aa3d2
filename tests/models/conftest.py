"""Tiny ONNX models built in the test, meeting (or breaking) the model contract."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from models.contract import METADATA_KEY


def contract_json(**overrides: Any) -> str:
    import json

    base: dict[str, Any] = {
        "kind": "depth",
        "name": "tiny",
        "licence": "Apache-2.0",
        "input": {"width": 64, "height": 32, "resize": "area"},
        "depth": {"output": "sigmoid_disparity", "min_depth_m": 0.1, "max_depth_m": 100.0, "multiplier": 1.0},
    }
    base.update(overrides)
    return json.dumps({k: v for k, v in base.items() if v is not None})


def save(model: onnx.ModelProto, path: Path, contract: str | None) -> Path:
    if contract is not None:
        entry = model.metadata_props.add()
        entry.key, entry.value = METADATA_KEY, contract
    onnx.save(model, str(path))
    return path


def _model(nodes: list[Any], inputs: list[Any], outputs: list[Any], inits: list[Any] | None = None) -> onnx.ModelProto:
    graph = helper.make_graph(nodes, "tiny", inputs, outputs, initializer=inits or [])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model


def depth_model(h: int | str = 32, w: int | str = 64) -> onnx.ModelProto:
    """disparity = sigmoid(mean over channels)."""
    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, h, w])
    y = helper.make_tensor_value_info("disparity", TensorProto.FLOAT, [1, 1, h, w])
    nodes = [
        helper.make_node("ReduceMean", ["image"], ["m"], axes=[1], keepdims=1),
        helper.make_node("Sigmoid", ["m"], ["disparity"]),
    ]
    return _model(nodes, [x], [y])


def flow_pair_model(u: float, v: float) -> onnx.ModelProto:
    """A constant flow (u, v) at half resolution: Conv with zero weights and bias (u, v), stride 2."""
    a = helper.make_tensor_value_info("first", TensorProto.FLOAT, ["n", 3, "h", "w"])
    b = helper.make_tensor_value_info("second", TensorProto.FLOAT, ["n", 3, "h", "w"])
    y = helper.make_tensor_value_info("flow", TensorProto.FLOAT, ["n", 2, "h2", "w2"])
    weight = numpy_helper.from_array(np.zeros((2, 3, 1, 1), np.float32), "W")
    bias = numpy_helper.from_array(np.array([u, v], np.float32), "B")
    nodes = [
        helper.make_node("Add", ["first", "second"], ["s"]),
        helper.make_node("Conv", ["s", "W", "B"], ["flow"], strides=[2, 2]),
    ]
    return _model(nodes, [a, b], [y], [weight, bias])


def features_model() -> onnx.ModelProto:
    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, "h", "w"])
    y = helper.make_tensor_value_info("pyramid_0", TensorProto.FLOAT, [1, 3, "h2", "w2"])
    return _model(
        [helper.make_node("AveragePool", ["image"], ["pyramid_0"], kernel_shape=[2, 2], strides=[2, 2])], [x], [y]
    )


def decoder_model() -> onnx.ModelProto:
    """flow = (mean(first) − mean(second), 0) per pixel: sign tells the direction."""
    a = helper.make_tensor_value_info("first_0", TensorProto.FLOAT, ["n", 3, "h", "w"])
    b = helper.make_tensor_value_info("second_0", TensorProto.FLOAT, ["n", 3, "h", "w"])
    y = helper.make_tensor_value_info("flow", TensorProto.FLOAT, ["n", 2, "h", "w"])
    weight = numpy_helper.from_array(
        np.array([[[[1.0]], [[1.0]], [[1.0]]], [[[0.0]], [[0.0]], [[0.0]]]], np.float32) / 3, "W"
    )
    nodes = [helper.make_node("Sub", ["first_0", "second_0"], ["d"]), helper.make_node("Conv", ["d", "W"], ["flow"])]
    return _model(nodes, [a, b], [y], [weight])


@pytest.fixture
def tiny_models(tmp_path: Path) -> dict[str, Path]:
    flow_spec = {"output_stride": 2, "output_scale": 1.0}
    return {
        "depth": save(depth_model(), tmp_path / "depth.onnx", contract_json()),
        "flow_pair": save(
            flow_pair_model(1.5, -0.5), tmp_path / "flow_pair.onnx",
            contract_json(kind="flow_pair", depth=None, flow=flow_spec, input={"resize": "bilinear_align_corners"}),
        ),
        "flow_features": save(
            features_model(), tmp_path / "flow_features.onnx",
            contract_json(kind="flow_features", depth=None, input={},
                          flow={**flow_spec, "decoder_file": "flow_decoder.onnx", "num_feature_tensors": 1}),
        ),
        "flow_decoder": save(
            decoder_model(), tmp_path / "flow_decoder.onnx",
            contract_json(kind="flow_decoder", depth=None, input={}, flow={**flow_spec, "num_feature_tensors": 1}),
        ),
    }  # fmt: skip
