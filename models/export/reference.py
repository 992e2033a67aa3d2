"""Parity of the PyTorch definitions with the stored reference vectors (random weights, real images)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from models.export.liteflownet import LiteFlowNet
from models.export.monodepth2 import DepthDecoder, ResnetEncoder

__all__ = ["load_npz_state", "relative_error", "verify_reference"]


def load_npz_state(module: nn.Module, path: Path) -> None:
    """Load a state dict stored as .npz (float16 parameters are cast to float32), strictly."""
    data = np.load(path)
    state = {
        k: torch.from_numpy(data[k].astype(np.float32) if data[k].dtype.kind == "f" else data[k]) for k in data.files
    }
    module.load_state_dict(state, strict=True)


def relative_error(output: np.ndarray, reference: np.ndarray) -> float:
    """max |output − reference| / max |reference|."""
    return float(np.abs(output - reference).max() / max(float(np.abs(reference).max()), 1e-12))


def verify_reference(folder: Path) -> dict[str, Any]:
    """Per network, the relative error of the output DF-VO uses (LiteFlowNet level 1, monodepth2 scale-0
    disparity) of the PyTorch definitions, plus every stored tensor in ``details``, also for LiteFlowNet's
    reuse path (what the exported graphs compute) and for the definitions in float64."""
    net = LiteFlowNet().eval()
    load_npz_state(net, folder / "liteflownet_random_state.npz")
    io = np.load(folder / "liteflownet_io.npz")
    first, second = torch.from_numpy(io["first"]), torch.from_numpy(io["second"])

    def errors(flows: list[torch.Tensor]) -> dict[str, float]:
        return {f"flow_level{k}": relative_error(f.numpy(), io[f"flow_level{k}"]) for k, f in enumerate(flows, 1)}

    with torch.no_grad():
        flow_err = errors(net.forward_reference(first, second))
        # what the exported graphs compute (per-image reuse, summation in another order), and the same
        # definitions in float64: with random weights level 1 amplifies float32 rounding, and the
        # float64 distance is how far from exact the stored float32 vectors themselves are
        reuse_err = errors(net(first, second))
        float64_err = errors([f.float() for f in net.double().forward_reference(first.double(), second.double())])

    encoder, decoder = ResnetEncoder().eval(), DepthDecoder().eval()
    load_npz_state(encoder, folder / "monodepth2_encoder_random_state.npz")
    load_npz_state(decoder, folder / "monodepth2_decoder_random_state.npz")
    io = np.load(folder / "monodepth2_io.npz")
    with torch.no_grad():
        feats = encoder(torch.from_numpy(io["image"]))
        disps = decoder(feats)
    depth_err = {f"feature{k}": relative_error(f.numpy(), io[f"feature{k}"]) for k, f in enumerate(feats)}
    depth_err |= {f"disp_scale{k}": relative_error(d.numpy(), io[f"disp_scale{k}"]) for k, d in enumerate(disps)}
    return {
        "liteflownet": flow_err["flow_level1"],
        "monodepth2": depth_err["disp_scale0"],
        "details": {
            "liteflownet": flow_err, "liteflownet_reuse_path": reuse_err, "liteflownet_float64": float64_err,
            "monodepth2": depth_err,
        },
    }  # fmt: skip
