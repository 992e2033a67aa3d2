"""ONNX files, with the model contract, from trained state dicts (any multiple-of-32 input size)."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from models.contract import DepthOutput, DepthSpec, FlowSpec, InputSpec, ModelContract, ModelKind, ResizeMode
from models.export.onnx_export import export_module, sha256_of
from models.training.losses import MAX_DEPTH_M, MIN_DEPTH_M
from models.training.nets import DepthNet, FlowNet

__all__ = ["KITTI_NC_LICENCE", "OPEN_LICENCE", "export_trained_depth", "export_trained_flow"]

KITTI_NC_LICENCE = (
    "CC-BY-NC-SA-3.0 (weights trained on KITTI frames, CC BY-NC-SA 3.0, and TUM RGB-D frames, CC BY 4.0)"
)
OPEN_LICENCE = (
    "CC-BY-4.0 (weights trained on the project's renders, Apache-2.0, and TUM RGB-D fr1/xyz frames, CC BY 4.0: "
    "J. Sturm et al., A Benchmark for the Evaluation of RGB-D SLAM Systems, IROS 2012)"
)


class _Pair(nn.Module):
    def __init__(self, net: FlowNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, first: Tensor, second: Tensor) -> Tensor:
        return self.net(first, second)


# the recipe's cameras: KITTI's at 1.65 m above the road, the renders' at 1.5–1.8 m (the evidence for the
# network's metres, dfvo_core.metric_check; its TUM frames teach shape only)
TRAINING_CAMERA_HEIGHT_M = (1.5, 1.8)
# camera-aware depth: the metres refer to KITTI odometry's rectified camera (fx 707.0912 px at 1226 px wide,
# sequences 06 and 07; the renders jitter around it) — other lenses are rescaled (models.sources)
TRAINING_FOCAL_RATIO = 707.0912 / 1226


def export_trained_depth(state: Path, out: Path, name: str, provenance: dict[str, str], *,
                         licence: str = KITTI_NC_LICENCE, focal_ratio: float | None = TRAINING_FOCAL_RATIO,
                         canonical_fx_px: float | None = None,
                         camera_height_m: tuple[float, float] | None = TRAINING_CAMERA_HEIGHT_M,
                         standardise: bool = False) -> Path:  # fmt: skip
    """``licence``, the camera-awareness (``focal_ratio``: the output rescaled from the canonical camera's fx /
    width; or ``canonical_fx_px``: the input resized to that focal length) and ``camera_height_m`` (the
    training cameras' heights) go into the contract; the defaults are the KITTI-trained recipe's. ``standardise``: as
    the network was trained (``DepthNet``)."""
    net = DepthNet(standardise=standardise)
    net.load_state_dict(torch.load(state, map_location="cpu", weights_only=True))
    contract = ModelContract(
        kind=ModelKind.DEPTH, name=name, input=InputSpec(resize=ResizeMode.AREA),
        depth=DepthSpec(output=DepthOutput.SIGMOID_DISPARITY, min_depth_m=MIN_DEPTH_M, max_depth_m=MAX_DEPTH_M,
                        camera_height_m=camera_height_m, focal_ratio=focal_ratio,
                        canonical_fx_px=canonical_fx_px),
        licence=licence, provenance=provenance | {"state_dict_sha256": sha256_of(state)},
    )  # fmt: skip
    dynamic = {"image": {2: "height", 3: "width"}, "disparity": {2: "height", 3: "width"}}
    return export_module(net.eval(), (torch.rand(1, 3, 192, 640),), out, ["image"], ["disparity"], dynamic, contract)


def export_trained_flow(state: Path, out: Path, name: str, provenance: dict[str, str]) -> Path:
    net = FlowNet()
    net.load_state_dict(torch.load(state, map_location="cpu", weights_only=True))
    contract = ModelContract(
        kind=ModelKind.FLOW_PAIR, name=name, input=InputSpec(resize=ResizeMode.AREA),
        flow=FlowSpec(output_stride=4, output_scale=1.0),
        licence=KITTI_NC_LICENCE, provenance=provenance | {"state_dict_sha256": sha256_of(state)},
    )  # fmt: skip
    axes = {0: "batch", 2: "height", 3: "width"}
    dynamic = {"first": axes, "second": axes, "flow": axes}
    x = torch.rand(1, 3, 192, 640)
    return export_module(_Pair(net).eval(), (x, x), out, ["first", "second"], ["flow"], dynamic, contract)
