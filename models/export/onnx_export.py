"""Export the PyTorch definitions to ONNX files that carry the model contract."""

from __future__ import annotations

import hashlib
import warnings
from collections.abc import Sequence
from pathlib import Path

import onnx
import torch
from torch import Tensor, nn

from models.contract import (
    METADATA_KEY,
    DepthOutput,
    DepthSpec,
    FlowSpec,
    InputSpec,
    ModelContract,
    ModelKind,
    ResizeMode,
)
from models.export.liteflownet import FIRST_INPUTS, SECOND_INPUTS, LiteFlowNet
from models.export.monodepth2 import Monodepth2

__all__ = ["OPSET", "export_depth", "export_flow", "export_module", "sha256_of"]

OPSET = 17
NUM_PYRAMID = 21  # per image: its pyramid, projections and first-image terms (models.export.liteflownet)


def sha256_of(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


class _Features(nn.Module):
    def __init__(self, net: LiteFlowNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, image: Tensor) -> tuple[Tensor, ...]:
        return tuple(self.net.features(image))


class _Decoder(nn.Module):
    def __init__(self, net: LiteFlowNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, *pyramids: Tensor) -> Tensor:
        n = len(FIRST_INPUTS)
        return self.net.decode(list(pyramids[:n]), list(pyramids[n:]))[0]


def export_module(module: nn.Module, args: tuple[Tensor, ...], path: Path, inputs: Sequence[str],
                  outputs: Sequence[str], dynamic: dict[str, dict[int, str]],
                  contract: ModelContract) -> Path:  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    # The TorchScript exporter: its graphs are plain ONNX ops that ONNX Runtime and OpenVINO both run;
    # it warns that it is deprecated (itself and its internals) and that strided slices are not
    # constant-folded (there is nothing to fold). Those warnings are silenced here, and only here.
    with torch.no_grad(), warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning)  # the exporter's own deprecations
        warnings.filterwarnings("ignore", message=".*Constant folding.*", category=UserWarning)
        torch.onnx.export(
            module, args, str(path), input_names=list(inputs), output_names=list(outputs),
            dynamic_axes=dynamic, opset_version=OPSET, dynamo=False,
        )  # fmt: skip
    model = onnx.load(str(path))
    entry = model.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, contract.to_json()
    onnx.save(model, str(path))
    return path


def export_depth(net: Monodepth2, out: Path, width: int, height: int, multiplier: float, licence: str,
                 provenance: dict[str, str]) -> Path:  # fmt: skip
    """``depth_<W>x<H>.onnx``: image (1,3,H,W) RGB in [0,1] → sigmoid disparity (1,1,H,W)."""
    contract = ModelContract(
        kind=ModelKind.DEPTH, name="monodepth2-resnet18",
        input=InputSpec(width=width, height=height, resize=ResizeMode.LANCZOS),
        depth=DepthSpec(
            output=DepthOutput.SIGMOID_DISPARITY, min_depth_m=0.1, max_depth_m=100.0, multiplier=multiplier
        ),
        licence=licence, provenance=provenance,
    )  # fmt: skip
    dummy = torch.rand(1, 3, height, width)
    path = out / f"depth_{width}x{height}.onnx"
    return export_module(net.eval(), (dummy,), path, ["image"], ["disparity"], {}, contract)


def export_flow(net: LiteFlowNet, out: Path, width: int, height: int, licence: str,
                provenance: dict[str, str]) -> tuple[Path, Path]:  # fmt: skip
    """``flow_features_<W>x<H>.onnx`` (image → its ``NUM_PYRAMID`` per-image tensors) and
    ``flow_decoder_<W>x<H>.onnx`` (the first image's ``FIRST_INPUTS`` and the second's ``SECOND_INPUTS``,
    named ``first_<i>`` / ``second_<i>`` and listed in the contract; any batch → level-1 flow at half
    resolution, in level-1 pixels)."""
    net = net.eval()
    stem = f"{width}x{height}"
    decoder_name = f"flow_decoder_{stem}.onnx"
    common = dict(licence=licence, provenance=provenance, input=InputSpec(width=width, height=height))
    features_contract = ModelContract(
        kind=ModelKind.FLOW_FEATURES, name="liteflownet",
        flow=FlowSpec(output_stride=2, output_scale=1.0, decoder_file=decoder_name, num_feature_tensors=NUM_PYRAMID),
        **common,
    )  # fmt: skip
    decoder_contract = ModelContract(
        kind=ModelKind.FLOW_DECODER, name="liteflownet",
        flow=FlowSpec(output_stride=2, output_scale=1.0, num_feature_tensors=NUM_PYRAMID,
                      first_inputs=FIRST_INPUTS, second_inputs=SECOND_INPUTS), **common,
    )  # fmt: skip
    image = torch.rand(1, 3, height, width)
    pyr_names = [f"pyramid_{i}" for i in range(NUM_PYRAMID)]
    f_path = export_module(_Features(net), (image,), out / f"flow_features_{stem}.onnx", ["image"], pyr_names, {},
                     features_contract)  # fmt: skip
    with torch.no_grad():
        pyr = net.features(image)
    ins = [f"first_{i}" for i in FIRST_INPUTS] + [f"second_{i}" for i in SECOND_INPUTS]
    dynamic = {name: {0: "batch"} for name in ins} | {"flow": {0: "batch"}}
    args = (*[pyr[i] for i in FIRST_INPUTS], *[pyr[i] for i in SECOND_INPUTS])
    d_path = export_module(_Decoder(net), args, out / decoder_name, ins, ["flow"], dynamic, decoder_contract)
    return f_path, d_path
