"""PyTorch definitions, checkpoint conversion and ONNX parity (needs the torch extra)."""

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs PyTorch: pip install -e '.[torch]'")
from torch import nn  # noqa: E402

from models.export.convert import export_models, load_liteflownet, load_monodepth2  # noqa: E402
from models.export.liteflownet import LiteFlowNet, correlation, correlation_by_shifts  # noqa: E402
from models.export.monodepth2 import Monodepth2  # noqa: E402
from models.sources import OnnxDepth, OnnxFlow  # noqa: E402
from tests.conftest import shared  # noqa: E402


def manifest(name: str) -> list[tuple[str, list[int]]]:
    import json

    data = json.loads(shared("../models/checkpoint-manifests.json").read_text())
    return [(k, v) for k, v in data[name]]


@pytest.mark.shared_data
def test_state_dicts_equal_the_published_checkpoints() -> None:
    lfn = [(k, list(v.shape)) for k, v in LiteFlowNet().state_dict().items()]
    assert lfn == manifest("liteflownet")
    md = Monodepth2()
    assert [(k, list(v.shape)) for k, v in md.encoder.state_dict().items()] == manifest("monodepth2_encoder_resnet18")
    assert [(k, list(v.shape)) for k, v in md.decoder.state_dict().items()] == manifest("monodepth2_depth_decoder")


REFERENCE_TENSORS = {
    "liteflownet": [f"flow_level{k}" for k in range(1, 6)],
    "monodepth2": [*(f"feature{k}" for k in range(5)), *(f"disp_scale{k}" for k in range(4))],
}


@pytest.mark.shared_data
def test_reference_vectors_are_reproduced() -> None:
    """Every stored tensor within its noise-floor bound, for the reference computation, the reuse path the
    exported graphs compute and float64 (bounds: models.export.reference)."""
    from models.export.reference import verify_reference

    report = verify_reference(shared("../models/reference-vectors"))
    evaluations = {"liteflownet": ["liteflownet", "liteflownet_reuse_path", "liteflownet_float64"],
                   "monodepth2": ["monodepth2", "monodepth2_float64"]}  # fmt: skip
    for net, names in evaluations.items():
        assert list(report["bounds"][net]) == REFERENCE_TENSORS[net]
        for name in names:
            assert list(report["details"][name]) == REFERENCE_TENSORS[net]
    assert report["passed"], "\n".join(report["failures"])
    assert report["liteflownet"] == report["details"]["liteflownet"]["flow_level1"]
    assert report["monodepth2"] == report["details"]["monodepth2"]["disp_scale0"]


# One weight tensor scaled by 1 + 1e-3 fails the check. Of the tensors tried (issue 17), the check caught 8 of 11
# LiteFlowNet ones (errors 5–380 bounds at some level for the feature extractor and the decoders of levels 2–5;
# 1.2 for level 1's last matching conv) and missed the 3 of level 1's regularisation (0.38 of the bound): they
# move level 1 only, by ~1.5 noise floors, where the floor is float32 rounding amplified 10⁴×. monodepth2: 3 of 7
# (encoder conv1 2.6 bounds, the last decoder conv 1.1, disparity head 0 1.3); its feature bounds (~1e-3) are set
# by the float16 storage of the BatchNorm statistics, which a coherent 1e-3 scale of a deeper conv approaches only.
@pytest.mark.shared_data
@pytest.mark.parametrize(
    ("network", "tensor", "failing"),
    [("liteflownet", "moduleFeatures.moduleOne.0.weight", "flow_level1"),
     ("monodepth2", "encoder.encoder.conv1.weight", "feature0")],
)  # fmt: skip
def test_a_perturbed_weight_fails_the_check(network: str, tensor: str, failing: str) -> None:
    from models.export.reference import check_liteflownet, check_monodepth2

    def perturb(module: nn.Module) -> None:
        with torch.no_grad():
            module.get_parameter(tensor).mul_(1 + 1e-3)

    check = {"liteflownet": check_liteflownet, "monodepth2": check_monodepth2}[network]
    failures = check(shared("../models/reference-vectors"), perturb).failures()
    assert any(line.startswith(f"{network} {failing}: relative error ") for line in failures), failures


def test_reuse_path_is_the_reference_computation() -> None:
    """Per-image terms, split convolutions, the band correlation and the strided warp change the
    summation order only (small input: few levels amplify)."""
    torch.manual_seed(1)
    net = LiteFlowNet().eval()
    a, b = torch.rand(2, 3, 64, 128), torch.rand(2, 3, 64, 128)
    with torch.no_grad():
        for fast, ref in zip(net(a, b), net.forward_reference(a, b), strict=True):
            assert float((fast - ref).abs().max() / ref.abs().max()) < 1e-5


def test_correlation_semantics() -> None:
    a = torch.randn(1, 4, 9, 11)
    b = torch.randn(1, 4, 9, 11)
    out = correlation(a, b, stride=1)
    assert out.shape == (1, 49, 9, 11)
    # displacement (dy, dx) = (1, −2) is channel (1+3)·7 + (−2+3); at (4, 5) it reads b[4+1, 5−2]
    assert out[0, 4 * 7 + 1, 4, 5] == pytest.approx(float((a[0, :, 4, 5] * b[0, :, 5, 3]).mean()), abs=1e-6)
    assert out[0, 3 * 7 + 3, 0, 0] == pytest.approx(float((a[0, :, 0, 0] * b[0, :, 0, 0]).mean()), abs=1e-6)
    assert out[0, 0, 0, 0] == 0  # (−3, −3) from (0, 0) is padding
    assert correlation(a, b, stride=2).shape == (1, 49, 5, 6)
    for stride in (1, 2):
        assert torch.allclose(correlation(a, b, stride), correlation_by_shifts(a, b, stride), atol=1e-6)


def test_checkpoints_convert_and_run_in_onnx_runtime(tmp_path: Path) -> None:
    torch.manual_seed(0)
    flow_ckpt = tmp_path / "network-default.pytorch"
    torch.save(LiteFlowNet().state_dict(), flow_ckpt)
    md = Monodepth2()
    (tmp_path / "md").mkdir()
    torch.save(
        {**md.encoder.state_dict(), "height": 64, "width": 128, "use_stereo": True}, tmp_path / "md" / "encoder.pth"
    )
    torch.save(md.decoder.state_dict(), tmp_path / "md" / "depth.pth")
    assert load_monodepth2(tmp_path / "md")[1:] == (128, 64)
    load_liteflownet(flow_ckpt)

    report = export_models(flow_ckpt, tmp_path / "md", tmp_path / "onnx", [(128, 64)])
    names = sorted(p.name for p in report.files)
    assert names == ["depth_128x64.onnx", "flow_decoder_128x64.onnx", "flow_features_128x64.onnx"]
    assert all(err < 1e-3 for err in report.parity.values()), report.parity

    flow = OnnxFlow(tmp_path / "onnx" / "flow_features_128x64.onnx")
    assert flow.contract.provenance["network-default.pytorch"]
    rng = np.random.default_rng(0)
    a, b = rng.integers(0, 255, (64, 128, 3), np.uint8), rng.integers(0, 255, (64, 128, 3), np.uint8)
    pair = flow.flow_pair(a, b)
    net = load_liteflownet(flow_ckpt)
    with torch.no_grad():
        ta = torch.from_numpy(a[:, :, ::-1].astype(np.float32).transpose(2, 0, 1)[None] / 255.0)
        tb = torch.from_numpy(b[:, :, ::-1].astype(np.float32).transpose(2, 0, 1)[None] / 255.0)
        expected = net(torch.cat([ta, tb]), torch.cat([tb, ta]))[0].numpy()
    half_res = pair.forward_hw2[::2, ::2] / 2  # working 128x64 → level 1 is 64x32 in level-1 pixels
    # align_corners upsampling puts level-1 samples at working pixels 0, 2.03…; compare at the corners
    assert half_res[0, 0] == pytest.approx(expected[0, :, 0, 0], rel=1e-3, abs=1e-4)
    assert pair.backward_hw2[-1, -1] / 2 == pytest.approx(expected[1, :, -1, -1], rel=1e-3, abs=1e-4)
    depth = OnnxDepth(tmp_path / "onnx" / "depth_128x64.onnx")
    assert depth.contract.depth is not None and depth.contract.depth.multiplier == 5.4
    _exact_engines_agree(tmp_path / "onnx", a, b)


def _exact_engines_agree(folder: Path, a: np.ndarray, b: np.ndarray) -> None:
    """The exact path on OpenVINO (FP32) equals it on ONNX Runtime, also from several threads at once."""
    pytest.importorskip("openvino", reason="the OpenVINO exact engine needs the 'fast' extra")
    from concurrent.futures import ThreadPoolExecutor

    from dfvo_core import Frame, Intrinsics
    from dfvo_core.frames import FramePreparer
    from models.runtime import Engine, RuntimeOptions

    engines = {e: RuntimeOptions(engine=e) for e in (Engine.ONNXRUNTIME, Engine.OPENVINO)}
    flows = {e: OnnxFlow(folder / "flow_features_128x64.onnx", o) for e, o in engines.items()}
    depths = {e: OnnxDepth(folder / "depth_128x64.onnx", o) for e, o in engines.items()}
    assert flows[Engine.OPENVINO].runner.backend == "openvino-f32"
    assert depths[Engine.ONNXRUNTIME].runner.backend == "onnxruntime"
    ref = flows[Engine.ONNXRUNTIME].flow_pair(a, b)
    scale = float(np.abs(ref.forward_hw2).max())
    with ThreadPoolExecutor(4) as pool:  # one network, concurrent calls (the service shares networks)
        pairs = list(pool.map(lambda _: flows[Engine.OPENVINO].flow_pair(a, b), range(4)))
    for pair in pairs:
        assert np.abs(pair.forward_hw2 - ref.forward_hw2).max() <= 1e-5 * scale
        assert np.abs(pair.backward_hw2 - ref.backward_hw2).max() <= 1e-5 * scale
    frame = FramePreparer(Intrinsics(100.0, 100.0, 63.5, 31.5, 128, 64), (128, 64)).prepare(Frame(0, a))
    d_ort, d_ov = (depths[e].depth(frame) for e in engines)
    assert d_ort is not None and d_ov is not None
    assert np.abs(d_ov - d_ort).max() <= 1e-5 * float(np.abs(d_ort).max())
    # the fast path (BF16, feature tensors handed between its graphs as BF16) stays close to exact
    from models.runtime import Precision, fast_path_support

    if not fast_path_support()[0]:
        return
    fast = OnnxFlow(folder / "flow_features_128x64.onnx", RuntimeOptions(Precision.FAST))
    assert fast.runner.backend == "openvino-bf16"
    first = fast.flow_pair(a, b)
    second = fast.flow_pair(b, a)  # b's BF16 features from the cache
    for got, want in ((first.forward_hw2, ref.forward_hw2), (first.backward_hw2, ref.backward_hw2),
                      (second.forward_hw2, ref.backward_hw2), (second.backward_hw2, ref.forward_hw2)):  # fmt: skip
        assert np.abs(got - want).max() <= 0.05 * scale
    assert fast.feature_runs == 3  # a, b, then a again (a stream keeps only its latest image)
