"""Small depth and flow networks sized for a 2-core CPU (tens of milliseconds at 640×192)."""

from __future__ import annotations

import math
from typing import cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.correlation import band_correlation

__all__ = ["DepthNet", "FlowNet", "cosine_cost_volume", "count_parameters", "warp"]


def count_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.ELU(inplace=True))


class _Encoder(nn.Module):
    """Grey-level pyramid encoder: levels at strides 2, 4, …, 2^len(channels)."""

    def __init__(self, channels: tuple[int, ...], in_channels: int = 1) -> None:
        super().__init__()
        blocks, cin = [], in_channels
        for c in channels:
            blocks.append(nn.Sequential(_conv(cin, c, 2), _conv(c, c)))
            cin = c
        self.blocks = nn.ModuleList(blocks)

    def forward(self, x: Tensor) -> list[Tensor]:
        feats = []
        for block in self.blocks:
            x = block(x)
            feats.append(x)
        return feats


def _grey(image: Tensor) -> Tensor:
    """(B,3,H,W) RGB in [0,1] → (B,1,H,W) normalised grey: colour and grey cameras look alike."""
    return (image.mean(dim=1, keepdim=True) - 0.45) / 0.225


class DepthNet(nn.Module):
    """U-Net from one RGB image in [0,1] to a sigmoid disparity at full resolution (monodepth2's
    output convention: ``1/depth = 1/max + (1/min − 1/max)·σ``).

    ``standardise``: the grey image is brought to zero mean and unit deviation first, so that an image's
    overall brightness and contrast (which say more about the camera and the light than about distance, and
    which told a network trained on indoor photographs and rendered streets the two apart) cannot be used."""

    def __init__(self, channels: tuple[int, ...] = (16, 32, 64, 96, 128),
                 decoder: tuple[int, ...] = (96, 64, 32, 16, 16), standardise: bool = False) -> None:  # fmt: skip
        super().__init__()
        self.standardise = standardise
        self.encoder = _Encoder(channels)
        skips = [*channels[:-1][::-1], 0]
        ups, cin = [], channels[-1]
        for c, skip in zip(decoder, skips, strict=True):
            ups.append(nn.ModuleList([_conv(cin, c), _conv(c + skip, c)]))  # (before, after) the upsampling
            cin = c
        self.ups = nn.ModuleList(ups)
        self.head = nn.Conv2d(decoder[-1], 1, 3, 1, 1)
        assert self.head.bias is not None
        nn.init.constant_(self.head.bias, -4.6)  # start near 10 m rather than 0.2 m

    def forward(self, image: Tensor) -> Tensor:
        grey = _grey(image)
        if self.standardise:
            mean = grey.mean(dim=(2, 3), keepdim=True)
            std = (grey - mean).square().mean(dim=(2, 3), keepdim=True).add(1e-4).sqrt()
            grey = (grey - mean) / std
        feats = self.encoder(grey)
        x = feats[-1]
        skips = [*feats[:-1][::-1], None]
        for block, skip in zip(self.ups, skips, strict=True):
            pre, post = cast(nn.ModuleList, block)
            x = F.interpolate(pre(x), scale_factor=2.0, mode="nearest")
            x = post(x if skip is None else torch.cat([x, skip], 1))
        return torch.sigmoid(self.head(x))


def cosine_cost_volume(f1: Tensor, f2: Tensor, radius: int) -> Tensor:
    """Local cost volume: cosine similarity of f1 with shift(f2, d) for |dx|, |dy| ≤ radius
    (channels ordered row by row, dy outer)."""
    return band_correlation(F.normalize(f1, dim=1), F.normalize(f2, dim=1), radius)


def warp(x: Tensor, flow: Tensor) -> Tensor:
    """Sample x at p + flow(p) (bilinear, zeros outside)."""
    h, w = x.shape[2:]
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=x.dtype, device=x.device), torch.arange(w, dtype=x.dtype, device=x.device), indexing="ij"
    )
    gx = (xs + flow[:, 0]) * (2.0 / (w - 1)) - 1.0
    gy = (ys + flow[:, 1]) * (2.0 / (h - 1)) - 1.0
    grid = torch.stack([gx, gy], -1)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


class _Level(nn.Module):
    """One coarse-to-fine step at stride ``stride``.

    Matching: a bank of ``patch``×``patch`` filters on the grey image pooled to this level, started as
    zero-mean deltas (so the cosine similarity of two descriptors starts as the normalised cross-
    correlation of the patches, a classic block matcher), then the soft-argmax of the cosine cost
    volume within ±``radius`` (a sharpness learnt per level). Then a residual from the cost volume,
    the first image's encoder features and the flow so far (zero at start)."""

    def __init__(self, stride: int, c: int, radius: int, patch: int) -> None:
        super().__init__()
        d, k2 = (2 * radius + 1) ** 2, patch * patch
        self.stride, self.radius = stride, radius
        self.describe = nn.Conv2d(1, k2, patch, 1, patch // 2)
        with torch.no_grad():
            self.describe.weight.copy_(torch.eye(k2).reshape(k2, 1, patch, patch) - 1.0 / k2)
            cast(Tensor, self.describe.bias).zero_()
        self.log_sharpness = nn.Parameter(torch.tensor(math.log(30.0)))
        self.residual = nn.Sequential(_conv(d + c + 2, 64), _conv(64, 48), _conv(48, 32), nn.Conv2d(32, 2, 3, 1, 1))
        head = cast(nn.Conv2d, self.residual[-1])
        nn.init.normal_(head.weight, std=1e-3)
        nn.init.zeros_(cast(Tensor, head.bias))
        offsets = torch.arange(-radius, radius + 1, dtype=torch.float32)
        dy, dx = torch.meshgrid(offsets, offsets, indexing="ij")
        rows = torch.stack([dx.reshape(-1), dy.reshape(-1), torch.ones(d)])
        self.register_buffer("moments", rows.reshape(3, d, 1, 1), persistent=False)

    def forward(self, grey1: Tensor, grey2: Tensor, context1: Tensor, flow: Tensor) -> Tensor:
        d1 = self.describe(F.avg_pool2d(grey1, self.stride))
        d2 = self.describe(F.avg_pool2d(grey2, self.stride))
        cost = cosine_cost_volume(d1, warp(d2, flow), self.radius)
        # soft-argmax: Σ softmax(s·cost)·d as one 1×1 convolution of exp(s·cost − max) with the rows
        # (dx, dy, 1), numerators over the normaliser (a channel softmax is slow in ONNX Runtime)
        logits = cost * self.log_sharpness.exp()
        weights = torch.exp(logits - logits.amax(1, keepdim=True))
        moments = F.conv2d(weights, cast(Tensor, self.moments))
        flow = flow + moments[:, :2] / moments[:, 2:]
        return flow + self.residual(torch.cat([cost, context1, flow], 1))


class FlowNet(nn.Module):
    """Coarse-to-fine flow (PWC-style: pyramid, warping, local correlation, residual estimators),
    matching by soft-argmax so that an untrained network already follows the images.

    The context encoder has the depth network's shape, so it can start from (and stay frozen at) the
    shipped depth model's encoder. Input: two RGB images in [0,1]; output: flow of the first to the
    second at 1/4 resolution, in pixels of that resolution."""

    def __init__(self, channels: tuple[int, ...] = (16, 32, 64, 96, 128), radius: int = 3, patch: int = 9) -> None:
        super().__init__()
        self.encoder = _Encoder(channels)
        strides = [2 ** (i + 1) for i in range(len(channels))]
        self.levels = nn.ModuleList(
            [_Level(s, c, radius, patch) for s, c in zip(strides[1:][::-1], channels[1:][::-1], strict=True)]
        )  # 1/32 … 1/4
        self.refine = nn.Sequential(_conv(channels[1] + 2, 32), _conv(32, 32), nn.Conv2d(32, 2, 3, 1, 1))
        head = cast(nn.Conv2d, self.refine[-1])
        nn.init.normal_(head.weight, std=1e-3)
        nn.init.zeros_(cast(Tensor, head.bias))

    def forward_all(self, image1: Tensor, image2: Tensor) -> list[Tensor]:
        """Flows at 1/32 … 1/4 (each in its own level's pixels), finest last."""
        g1, g2 = _grey(image1), _grey(image2)
        contexts = self.encoder(g1)[1:][::-1]
        flows: list[Tensor] = []
        flow: Tensor | None = None
        for level, context in zip(self.levels, contexts, strict=True):
            if flow is None:
                flow = torch.zeros_like(context[:, :2])
            else:
                flow = 2.0 * F.interpolate(flow, size=context.shape[2:], mode="bilinear", align_corners=False)
            flow = level(g1, g2, context, flow)
            flows.append(flow)
        assert flow is not None
        flows[-1] = flow + self.refine(torch.cat([contexts[-1], flow], 1))  # the 1/4 context
        return flows

    def forward(self, image1: Tensor, image2: Tensor) -> Tensor:
        return self.forward_all(image1, image2)[-1]
