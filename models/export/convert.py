"""Converters for the published DF-VO checkpoints: ``network-default.pytorch`` and a monodepth2 folder
(``encoder.pth``, ``depth.pth``) → ONNX files with the model contract, with ONNX-vs-PyTorch parity."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from models.export.liteflownet import FIRST_INPUTS, SECOND_INPUTS, LiteFlowNet
from models.export.monodepth2 import Monodepth2
from models.export.onnx_export import export_depth, export_flow, sha256_of
from models.export.reference import load_npz_state, relative_error

__all__ = [
    "ExportReport",
    "export_models",
    "load_liteflownet",
    "load_monodepth2",
    "save_reference_checkpoints",
]

LITEFLOWNET_LICENCE = "research purposes only (LiteFlowNet authors; sniklaus/pytorch-liteflownet weights)"
MONODEPTH2_LICENCE = "non-commercial (Niantic monodepth2 licence)"


def _strip_module_prefix(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k.removeprefix("module."): v for k, v in state.items()}


def load_liteflownet(path: Path) -> LiteFlowNet:
    """A LiteFlowNet from DF-VO's ``network-default.pytorch`` (a plain state dict)."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    net = LiteFlowNet()
    net.load_state_dict(_strip_module_prefix(state), strict=True)
    return net.eval()


def load_monodepth2(folder: Path) -> tuple[Monodepth2, int, int]:
    """(network, feed width, feed height) from a monodepth2 folder; ``encoder.pth`` carries the feed size."""
    enc = dict(torch.load(folder / "encoder.pth", map_location="cpu", weights_only=True))
    height, width = int(enc.pop("height", 192)), int(enc.pop("width", 640))
    enc.pop("use_stereo", None)
    net = Monodepth2()
    net.encoder.load_state_dict(_strip_module_prefix(enc), strict=True)
    dec = torch.load(folder / "depth.pth", map_location="cpu", weights_only=True)
    net.decoder.load_state_dict(_strip_module_prefix(dec), strict=True)
    return net.eval(), width, height


def save_reference_checkpoints(reference_dir: Path, out: Path) -> tuple[Path, Path]:
    """Write the random reference states in the published checkpoints' formats (for conversion tests)."""
    out.mkdir(parents=True, exist_ok=True)
    flow = LiteFlowNet()
    load_npz_state(flow, reference_dir / "liteflownet_random_state.npz")
    flow_path = out / "network-default.pytorch"
    torch.save(flow.state_dict(), flow_path)
    depth = Monodepth2()
    load_npz_state(depth.encoder, reference_dir / "monodepth2_encoder_random_state.npz")
    load_npz_state(depth.decoder, reference_dir / "monodepth2_decoder_random_state.npz")
    depth_dir = out / "monodepth2"
    depth_dir.mkdir(exist_ok=True)
    torch.save(
        {**depth.encoder.state_dict(), "height": 192, "width": 640, "use_stereo": True}, depth_dir / "encoder.pth"
    )
    torch.save(depth.decoder.state_dict(), depth_dir / "depth.pth")
    return flow_path, depth_dir


@dataclass(frozen=True)
class ExportReport:
    files: list[Path]
    parity: dict[str, float]  # ONNX vs PyTorch, relative error per exported graph


def _parity_image(width: int, height: int) -> np.ndarray:
    """A textured test image (rendered street), RGB in [0,1], NCHW."""
    from dfvo_core.camera import Intrinsics
    from dfvo_core.synthetic import StreetScene, street_trajectory

    cam = Intrinsics(0.58 * width, 0.58 * width, width / 2 - 0.5, height / 2 - 0.5, width, height)
    grey, _ = StreetScene(seed=1).render(cam, street_trajectory(2)[1])
    return np.repeat(grey[None, None].astype(np.float32) / 255.0, 3, axis=1)


def export_models(
    flow_checkpoint: Path | None,
    depth_folder: Path | None,
    out: Path,
    resolutions: list[tuple[int, int]],
    depth_multiplier: float = 5.4,
) -> ExportReport:
    import onnxruntime as ort

    files: list[Path] = []
    parity: dict[str, float] = {}
    if depth_folder is not None:
        depth_net, width, height = load_monodepth2(depth_folder)
        prov = {name: sha256_of(depth_folder / name) for name in ("encoder.pth", "depth.pth")}
        prov["converter"] = "dfvo export-models"
        path = export_depth(depth_net, out, width, height, depth_multiplier, MONODEPTH2_LICENCE, prov)
        image = _parity_image(width, height)
        with torch.no_grad():
            expected = depth_net(torch.from_numpy(image)).numpy()
        got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"image": image})[0]
        parity[path.name] = relative_error(got, expected)
        files.append(path)
    if flow_checkpoint is not None:
        net = load_liteflownet(flow_checkpoint)
        prov = {"network-default.pytorch": sha256_of(flow_checkpoint), "converter": "dfvo export-models"}
        for width, height in resolutions:
            f_path, d_path = export_flow(net, out, width, height, LITEFLOWNET_LICENCE, prov)
            a, b = _parity_image(width, height), np.ascontiguousarray(_parity_image(width, height)[:, :, :, ::-1])
            with torch.no_grad():
                expected = net.forward_reference(torch.from_numpy(a), torch.from_numpy(b))[0].numpy()
            fs = ort.InferenceSession(str(f_path), providers=["CPUExecutionProvider"])
            ds = ort.InferenceSession(str(d_path), providers=["CPUExecutionProvider"])
            pa, pb = fs.run(None, {"image": a}), fs.run(None, {"image": b})
            names = [i.name for i in ds.get_inputs()]
            feeds = [pa[i] for i in FIRST_INPUTS] + [pb[i] for i in SECOND_INPUTS]
            got = ds.run(None, dict(zip(names, feeds, strict=True)))[0]
            parity[f"{f_path.name} + {d_path.name}"] = relative_error(got, expected)
            files += [f_path, d_path]
    return ExportReport(files, parity)
