"""The training recipes on tiny inputs: losses are finite and fall, training is seeded, exports meet the contract."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dfvo_core import Frame, Intrinsics  # noqa: E402
from dfvo_core.frames import FramePreparer  # noqa: E402
from dfvo_core.se3 import se3_inverse  # noqa: E402
from dfvo_core.synthetic import StreetScene, flow_from_depth, street_trajectory  # noqa: E402
from models.contract import ModelKind  # noqa: E402
from models.registry import KITTI_NC_DEPTH_FILE, ZOO_DIR  # noqa: E402
from models.runtime import open_model  # noqa: E402
from models.sources import OnnxDepth  # noqa: E402
from models.training.depth import DepthExample, DepthRecipe, StereoClip, SupervisedSet, train_depth  # noqa: E402
from models.training.export import export_trained_depth, export_trained_flow  # noqa: E402
from models.training.flow import FlowPairExample, FlowRecipe, encoder_state_from_onnx, train_flow  # noqa: E402
from models.training.losses import photometric, ssim_distance  # noqa: E402
from models.training.nets import FlowNet  # noqa: E402

CAM = Intrinsics(fx=80.0, fy=80.0, cx=63.5, cy=31.5, width=128, height=64)


def _renders(n: int) -> tuple[list, list]:
    scene = StreetScene(seed=3)
    poses = street_trajectory(n, step_m=0.8, seed=3)
    return [scene.render(CAM, T) for T in poses], poses


def _clips() -> list[StereoClip]:
    renders, poses = _renders(4)
    scene = StreetScene(seed=3)
    b = 0.5
    shift = np.eye(4)
    shift[0, 3] = b
    rights = [scene.render(CAM, T @ shift)[0] for T in poses]
    clips = []
    for k in (1, 2):
        clips.append(StereoClip(
            left=renders[k][0], right=rights[k], prev_left=renders[k - 1][0], prev_right=rights[k - 1],
            next_left=renders[k + 1][0], next_right=rights[k + 1], K=CAM.K, baseline_m=b,
            T_prev_cur=se3_inverse(poses[k - 1]) @ poses[k], T_next_cur=se3_inverse(poses[k + 1]) @ poses[k],
            depth_left_m=renders[k][1],
        ))  # fmt: skip
    return clips


def test_photometric_is_zero_for_identical_images_and_positive_otherwise() -> None:
    x = torch.rand(1, 3, 16, 16)
    assert float(photometric(x, x).max()) < 1e-6
    assert float(photometric(x, torch.rand(1, 3, 16, 16)).mean()) > 0.05
    assert float(ssim_distance(x, 1 - x).min()) >= 0.0


def test_depth_training_is_seeded_and_lowers_the_loss(tmp_path: Path) -> None:
    clips = _clips()
    rendered = [DepthExample(im, d) for im, d in _renders(3)[0]]
    recipe = DepthRecipe(steps=12, clips_per_batch=2, crop_width=96, threads=1, log_every=1, checkpoint_every=12)
    sets = [SupervisedSet("rendered", rendered, 2, (64, 96), 0.2)]
    a = train_depth(clips, sets, recipe, tmp_path / "a", log=lambda _: None)
    b = train_depth(clips, sets, recipe, tmp_path / "b", log=lambda _: None)
    for pa, pb in zip(a.state_dict().values(), b.state_dict().values(), strict=True):
        assert torch.equal(pa, pb)
    rows = [json.loads(line) for line in (tmp_path / "a" / "depth_train.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["total"]) for r in rows)
    assert np.mean([r["total"] for r in rows[-3:]]) < np.mean([r["total"] for r in rows[:3]])
    onnx_path = export_trained_depth(tmp_path / "a" / "depth.pt", tmp_path / "d.onnx", "test-depth", {"seed": "0"})
    depth = OnnxDepth(onnx_path)
    assert depth.contract.kind is ModelKind.DEPTH and depth.contract.provenance["seed"] == "0"
    assert depth.contract.input.width is None  # any multiple-of-32 size


def test_supervised_only_training_with_zoom_and_degradation_is_seeded(tmp_path: Path) -> None:
    """The open recipe's shape: no stereo clips, sets of different sizes, zoomed and degraded crops; the
    export carries the licence, the canonical focal ratio and the camera heights it is given."""
    renders = [DepthExample(im, d) for im, d in _renders(3)[0]]
    zoomed = [DepthExample(cv2.resize(im, (160, 96)), cv2.resize(d, (160, 96), interpolation=cv2.INTER_NEAREST))
              for im, d in _renders(3)[0]]  # fmt: skip
    sets = [SupervisedSet("a", renders, 2, None, 1.0, degrade=True),
            SupervisedSet("b", zoomed, 2, (64, 96), 1.0, zoom=(0.7, 1.3))]  # fmt: skip
    recipe = DepthRecipe(steps=10, clips_per_batch=0, threads=1, log_every=1, checkpoint_every=10, standardise=True)
    a = train_depth([], sets, recipe, tmp_path / "a", log=lambda _: None)
    b = train_depth([], sets, recipe, tmp_path / "b", log=lambda _: None)
    for pa, pb in zip(a.state_dict().values(), b.state_dict().values(), strict=True):
        assert torch.equal(pa, pb)
    rows = [json.loads(line) for line in (tmp_path / "a" / "depth_train.jsonl").read_text().splitlines()]
    assert set(rows[0]) >= {"a", "b", "total"} and "photo" not in rows[0]
    assert np.mean([r["total"] for r in rows[-3:]]) < np.mean([r["total"] for r in rows[:3]])
    onnx_path = export_trained_depth(tmp_path / "a" / "depth.pt", tmp_path / "d.onnx", "t", {"seed": "0"},
                                     licence="CC-BY-4.0 (test)", focal_ratio=None, canonical_fx_px=80.0,
                                     camera_height_m=(1.0, 2.2), standardise=True)  # fmt: skip
    depth = OnnxDepth(onnx_path)
    spec = depth.contract
    assert spec.licence.startswith("CC-BY-4.0") and spec.depth is not None
    assert spec.depth.focal_ratio is None and spec.depth.canonical_fx_px == 80.0
    assert spec.depth.camera_height_m == (1.0, 2.2)
    # the exported graph is the trained one, standardisation included (ONNX Runtime against PyTorch)
    from models.training.depth import _tensor

    grey = renders[0].image
    expected = a(_tensor([grey])).detach().numpy()[0, 0]
    frame = FramePreparer(Intrinsics(40.0, 40.0, 63.5, 31.5, 128, 64), (128, 64)).prepare(Frame(0, grey))
    got = depth.depth(frame)  # fx 40 → fed at twice the size, 256×128
    assert got is not None and got.shape == (128, 256)
    direct = depth.runner.run({depth.runner.input_names[0]: _tensor([grey]).numpy()})[0][0, 0]
    np.testing.assert_allclose(direct, expected, atol=1e-4)


def test_zoom_divides_the_depth_target_by_the_zoom() -> None:
    from models.training.depth import _zoomed

    with pytest.raises(ValueError, match="zoom needs crop_hw"):
        SupervisedSet("z", [], 1, None, 1.0, zoom=(0.8, 1.2))

    image = np.arange(64 * 96, dtype=np.uint8).reshape(64, 96)
    depth = np.full((64, 96), 4.0, np.float32)
    img2, dep2 = _zoomed(image, depth, 1.5)
    assert img2.shape == dep2.shape == (96, 144)
    np.testing.assert_allclose(dep2, 4.0 / 1.5, rtol=1e-6)  # magnified: nearer, as the network sees it


def test_flow_training_runs_and_exports_a_flow_pair_model(tmp_path: Path) -> None:
    renders, poses = _renders(4)
    rendered = [
        FlowPairExample(a[0], b[0], flow_from_depth(a[1], CAM.K, se3_inverse(Tb) @ Ta))
        for a, b, Ta, Tb in zip(renders, renders[1:], poses, poses[1:], strict=False)
    ]
    real = [FlowPairExample(a[0], b[0]) for a, b in itertools.pairwise(renders)]
    recipe = FlowRecipe(steps=4, pairs_per_batch=2, rendered_per_batch=2, crop=(64, 96), threads=1, log_every=1,
                        checkpoint_every=4, mask_after=2)  # fmt: skip
    train_flow(real, rendered, recipe, tmp_path, log=lambda _: None)
    runner = open_model(export_trained_flow(tmp_path / "flow.pt", tmp_path / "f.onnx", "test-flow", {}))
    assert runner.contract.kind is ModelKind.FLOW_PAIR and runner.contract.flow is not None
    x = np.random.default_rng(0).random((2, 3, 64, 128), dtype=np.float32)
    out = runner.run({runner.input_names[0]: x, runner.input_names[1]: x[::-1].copy()})[0]
    assert out.shape == (2, 2, 16, 32) and np.isfinite(out).all()


def test_an_untrained_flow_network_already_follows_a_shift() -> None:
    """The matching design: zero-mean patch descriptors and a soft-argmax cost volume start as a block
    matcher, so training refines a working estimate instead of leaving the zero-flow minimum."""
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.random((96, 192)).astype(np.float32), (0, 0), 1.5)
    a = texture[:, 16:144]
    b = texture[:, 8:136]  # the second image sees the scene 8 px further right: flow (+8, 0)
    first = torch.from_numpy(np.repeat(a[None, None], 3, 1).copy())
    second = torch.from_numpy(np.repeat(b[None, None], 3, 1).copy())
    torch.manual_seed(0)
    with torch.no_grad():
        flow = FlowNet()(first, second)[0].numpy() * 4.0  # 1/4 resolution → full-resolution pixels
    inner = flow[:, 4:-4, 4:-4]
    assert abs(float(np.median(inner[0])) - 8.0) < 1.5 and abs(float(np.median(inner[1]))) < 1.0


def test_the_flow_encoder_loads_the_shipped_depth_encoder() -> None:
    state = encoder_state_from_onnx(ZOO_DIR / KITTI_NC_DEPTH_FILE)
    net = FlowNet()
    net.encoder.load_state_dict(state, strict=True)  # names and shapes match the depth network's encoder
    assert torch.equal(net.encoder.state_dict()["blocks.0.0.0.weight"], state["blocks.0.0.0.weight"])
