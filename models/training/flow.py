"""Training recipe of the project's flow network (the paper's flow loss, DF-VO §IV).

Per step: real consecutive pairs, both directions, with the photometric loss 0.85·(1−SSIM)/2 + 0.15·L1
on pixels that pass the forward–backward check, edge-aware smoothness of the flow, and the
forward–backward consistency term on those pixels; plus supervision the project generates itself:
rendered pairs with exact flow, and on the real pairs a teacher flow (OpenCV DIS, forward and backward,
kept only where it is forward–backward consistent), both as end-point error at every level.

Why the network starts as a block matcher (``nets.FlowNet``): from scratch, with these losses and a CPU's
budget of a few hundred steps, earlier versions settled in the zero-flow minimum on real frames (a
300-step run: mean |flow| 0.07 px on a KITTI pair; with the teacher, ~380 steps did not leave the
zero-flow level either). Matching by soft-argmax over zero-mean patch descriptors gives a working flow
before the first step, so the losses refine it instead of having to discover matching; the context
encoder is the shipped depth model's, frozen (``encoder_state_from_onnx``). Seeded; a number of steps
ends training.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import Tensor

from models.training.depth import _jitter, _tensor
from models.training.loop import optimise
from models.training.losses import edge_aware_smoothness, fb_consistency, photometric
from models.training.nets import FlowNet, warp

__all__ = ["FlowPairExample", "FlowRecipe", "train_flow"]

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]


@dataclass(frozen=True)
class FlowPairExample:
    """Two consecutive grey frames; ``flow`` (H,W,2) exact forward flow (rendered pairs);
    ``teacher`` (H,W,4) forward then backward teacher flow, NaN where it is not trusted (real pairs)."""

    first: U8
    second: U8
    flow: F32 | None = None
    teacher: F32 | None = None


@dataclass(frozen=True)
class FlowRecipe:
    steps: int = 2400
    seed: int = 0
    lr: float = 1e-3
    pairs_per_batch: int = 4
    rendered_per_batch: int = 2
    crop: tuple[int, int] = (160, 384)
    photometric: float = 1.0
    smoothness: float = 0.01
    consistency: float = 0.005
    rendered_supervision: float = 0.05
    teacher_supervision: float = 0.1
    threads: int = 2
    log_every: int = 50
    checkpoint_every: int = 250
    mask_after: int = 200
    freeze_encoder: bool = True


def _crops(examples: list[FlowPairExample], n: int, crop: tuple[int, int],
           rng: np.random.Generator) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:  # fmt: skip
    firsts, seconds, flows, teachers = [], [], [], []
    for i in rng.choice(len(examples), size=n, replace=False):
        ex = examples[int(i)]
        ch, cw = crop
        y0 = int(rng.integers(0, ex.first.shape[0] - ch + 1))
        x0 = int(rng.integers(0, ex.first.shape[1] - cw + 1))
        a, b = ex.first[y0 : y0 + ch, x0 : x0 + cw], ex.second[y0 : y0 + ch, x0 : x0 + cw]
        f = None if ex.flow is None else ex.flow[y0 : y0 + ch, x0 : x0 + cw].copy()
        t = None if ex.teacher is None else ex.teacher[y0 : y0 + ch, x0 : x0 + cw].copy()
        if rng.random() < 0.5:  # mirror
            a, b = a[:, ::-1], b[:, ::-1]
            if f is not None:
                f = f[:, ::-1].copy()
                f[..., 0] *= -1
            if t is not None:
                t = t[:, ::-1].copy()
                t[..., 0::2] *= -1
        if f is None and rng.random() < 0.5:  # time reversal (real pairs only; rendered flow is one-way)
            a, b = b, a
            if t is not None:
                t = np.concatenate([t[..., 2:], t[..., :2]], -1)
        jit = _jitter(rng)
        firsts.append(jit(np.ascontiguousarray(a)))
        seconds.append(jit(np.ascontiguousarray(b)))
        if f is not None:
            flows.append(np.ascontiguousarray(f))
        if t is not None:
            teachers.append(np.ascontiguousarray(t))
    gt = torch.from_numpy(np.stack(flows)).permute(0, 3, 1, 2) if flows else None
    teacher = torch.from_numpy(np.stack(teachers)).permute(0, 3, 1, 2) if len(teachers) == n else None
    return _tensor(firsts), _tensor(seconds), gt, teacher


def _full(flow: Tensor, hw: tuple[int, int]) -> Tensor:
    """Upsample a coarse flow to (h, w) and rescale it to full-resolution pixels."""
    h, w = hw
    up = F.interpolate(flow, size=(h, w), mode="bilinear", align_corners=False)
    return torch.stack([up[:, 0] * (w / flow.shape[3]), up[:, 1] * (h / flow.shape[2])], 1)


def _level_epe(levels: list[Tensor], gt: Tensor) -> Tensor:
    """Sum over levels of the mean end-point error (full-resolution pixels) where ``gt`` is finite."""
    known = torch.isfinite(gt[:, :1]).float()
    filled = torch.nan_to_num(gt, nan=0.0)
    loss = gt.new_zeros(())
    for flow in levels:
        h, w = flow.shape[2:]
        scale_x, scale_y = w / gt.shape[3], h / gt.shape[2]
        cover = F.interpolate(known, size=(h, w), mode="area")
        target = F.interpolate(filled * known, size=(h, w), mode="area") / cover.clamp(min=1e-6)
        target = torch.stack([target[:, 0] * scale_x, target[:, 1] * scale_y], 1)
        valid = (cover > 0.999).float()[:, 0]
        epe = (flow - target).norm(dim=1) / max(scale_x, 1e-6)  # in full-resolution pixels
        loss = loss + (epe * valid).sum() / valid.sum().clamp(min=1.0)
    return loss


def _unsupervised(net: FlowNet, a: Tensor, b: Tensor, use_mask: bool,
                  teacher: Tensor | None = None) -> dict[str, Tensor]:  # fmt: skip
    n = a.shape[0]
    levels = net.forward_all(torch.cat([a, b]), torch.cat([b, a]))
    flows = _full(levels[-1], a.shape[2:])  # type: ignore[arg-type]
    fwd, bwd = flows[:n], flows[n:]
    first, second = torch.cat([a, b]), torch.cat([b, a])
    other = torch.cat([bwd, fwd])
    warped_other = warp(other, flows)
    fb = fb_consistency(flows, warped_other)
    mag = (flows**2).sum(1, keepdim=True) + (warped_other**2).sum(1, keepdim=True)
    visible = (fb**2 < 0.01 * mag + 0.5).float().detach()
    if not use_mask:  # warm-up: occlusion masks of an untrained network mean nothing
        visible = torch.ones_like(visible)
    photo_map = photometric(warp(second, flows), first)
    photo = (photo_map * visible).sum() / visible.sum().clamp(min=1.0)
    fb_term = (fb * visible).sum() / visible.sum().clamp(min=1.0)
    smooth = edge_aware_smoothness(flows, first, normalise=False)
    parts = {"photo": photo, "fb": fb_term, "smooth": smooth, "visible": visible.mean()}
    if teacher is not None:  # rows: forward flows of (a→b), then backward (b→a)
        parts["teacher_epe"] = _level_epe(levels, torch.cat([teacher[:, :2], teacher[:, 2:]]))
    return parts


def _supervised(net: FlowNet, a: Tensor, b: Tensor, gt: Tensor) -> Tensor:
    return _level_epe(net.forward_all(a, b), gt)


def encoder_state_from_onnx(path: Path) -> dict[str, Tensor]:
    """The ``encoder.*`` weights of a depth model this project exported (its initialisers keep the
    PyTorch names), keyed as the flow network's encoder expects them."""
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    return {
        init.name.removeprefix("encoder."): torch.from_numpy(numpy_helper.to_array(init).copy())
        for init in model.graph.initializer
        if init.name.startswith("encoder.")
    }


def train_flow(real: list[FlowPairExample], rendered: list[FlowPairExample], recipe: FlowRecipe, out_dir: Path,
               encoder: dict[str, Tensor] | None = None, log: Callable[[str], None] = print) -> FlowNet:  # fmt: skip
    """Train (the encoder from ``encoder``, e.g. the shipped depth model's, frozen per the recipe);
    writes ``flow.pt`` and ``flow_train.jsonl`` into ``out_dir``."""
    torch.manual_seed(recipe.seed)
    torch.set_num_threads(recipe.threads)
    rng = np.random.default_rng(recipe.seed)
    net = FlowNet()
    if encoder is not None:
        net.encoder.load_state_dict(encoder, strict=True)
        if recipe.freeze_encoder:
            net.encoder.requires_grad_(False)
    def losses(step: int) -> tuple[Tensor, dict[str, Tensor]]:
        a, b, _, teacher = _crops(real, recipe.pairs_per_batch, recipe.crop, rng)
        parts = _unsupervised(net, a, b, step >= recipe.mask_after, teacher if recipe.teacher_supervision else None)
        total = recipe.photometric * parts["photo"] + recipe.smoothness * parts["smooth"]
        total = total + recipe.consistency * parts["fb"]
        if "teacher_epe" in parts:
            total = total + recipe.teacher_supervision * parts["teacher_epe"]
        if rendered and recipe.rendered_per_batch:
            ra, rb, gt, _ = _crops(rendered, recipe.rendered_per_batch, recipe.crop, rng)
            assert gt is not None
            parts["rendered_epe"] = _supervised(net, ra, rb, gt)
            total = total + recipe.rendered_supervision * parts["rendered_epe"]
        return total, parts

    optimise(net, losses, recipe.steps, recipe.lr, out_dir, "flow", recipe.log_every, recipe.checkpoint_every, log)
    return net.eval()
