"""Small depth and flow networks sized for a 2-core CPU (tens of milliseconds at 640×192)."""

from __future__ import annotations

from typing import cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["DepthNet", "FlowNet", "count_parameters"]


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
    output convention: ``1/depth = 1/max + (1/min − 1/max)·σ``)."""

    def __init__(self, channels: tuple[int, ...] = (16, 32, 64, 96, 128),
                 decoder: tuple[int, ...] = (96, 64, 32, 16, 16)) -> None:  # fmt: skip
        super().__init__()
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
        feats = self.encoder(_grey(image))
        x = feats[-1]
        skips = [*feats[:-1][::-1], None]
        for block, skip in zip(self.ups, skips, strict=True):
            pre, post = cast(nn.ModuleList, block)
            x = F.interpolate(pre(x), scale_factor=2.0, mode="nearest")
            x = post(x if skip is None else torch.cat([x, skip], 1))
        return torch.sigmoid(self.head(x))


def _correlation(f1: Tensor, f2: Tensor, radius: int) -> Tensor:
    """Local cost volume: mean over channels of f1·shift(f2, d) for |dx|, |dy| ≤ radius."""
    _, _, h, w = f1.shape
    padded = F.pad(f2, (radius, radius, radius, radius))
    costs = [
        (f1 * padded[:, :, dy : dy + h, dx : dx + w]).mean(1, keepdim=True)
        for dy in range(2 * radius + 1)
        for dx in range(2 * radius + 1)
    ]
    return F.leaky_relu(torch.cat(costs, 1), 0.1)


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


class FlowNet(nn.Module):
    """Coarse-to-fine flow (PWC-style: pyramid, warping, local correlation, residual estimators).

    Input: two RGB images in [0,1]; output: flow of the first to the second at 1/4 resolution, in
    pixels of that resolution."""

    def __init__(self, channels: tuple[int, ...] = (16, 32, 48, 64, 96), radius: int = 3) -> None:
        super().__init__()
        self.encoder = _Encoder(channels)
        self.radius = radius
        d = (2 * radius + 1) ** 2
        self.estimators = nn.ModuleList()
        for c in channels[1:][::-1]:  # levels 5 (1/32) … 2 (1/4)
            self.estimators.append(
                nn.Sequential(_conv(d + c + 2, 64), _conv(64, 48), _conv(48, 32), nn.Conv2d(32, 2, 3, 1, 1))
            )
        self.refine = nn.Sequential(_conv(channels[1] + 2, 32), _conv(32, 32), nn.Conv2d(32, 2, 3, 1, 1))
        heads = [cast(nn.Conv2d, cast(nn.Sequential, e)[-1]) for e in self.estimators]
        for head in [*heads, cast(nn.Conv2d, self.refine[-1])]:  # start from zero flow
            nn.init.normal_(head.weight, std=1e-3)
            nn.init.zeros_(cast(torch.Tensor, head.bias))

    def forward_all(self, image1: Tensor, image2: Tensor) -> list[Tensor]:
        """Flows at 1/32 … 1/4 (each in its own level's pixels), finest last."""
        f1s, f2s = self.encoder(_grey(image1)), self.encoder(_grey(image2))
        flows: list[Tensor] = []
        flow: Tensor | None = None
        for est, f1, f2 in zip(self.estimators, f1s[1:][::-1], f2s[1:][::-1], strict=True):
            if flow is None:
                flow = torch.zeros_like(f1[:, :2])
            else:
                flow = 2.0 * F.interpolate(flow, size=f1.shape[2:], mode="bilinear", align_corners=False)
            cost = _correlation(f1, warp(f2, flow), self.radius)
            flow = flow + est(torch.cat([cost, f1, flow], 1))
            flows.append(flow)
        assert flow is not None
        flow = flow + self.refine(torch.cat([f1s[1], flow], 1))
        flows[-1] = flow
        return flows

    def forward(self, image1: Tensor, image2: Tensor) -> Tensor:
        return self.forward_all(image1, image2)[-1]
