"""monodepth2 (Godard et al., ICCV 2019) ResNet-18 depth network as DF-VO runs it.

State-dict names equal those of monodepth2's ``encoder.pth`` (``encoder.*`` = torchvision's ResNet-18,
written out here so torchvision is not needed) and ``depth.pth`` (``decoder.<i>.conv.conv.*``). The
encoder normalises its input as ``(x − 0.45) / 0.225`` (one scalar for all channels); the decoder
upsamples by nearest neighbour, uses reflection-padded 3x3 convolutions with ELU and sigmoid disparity
heads at scales 0–3.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["DepthDecoder", "Monodepth2", "ResnetEncoder"]


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.downsample: nn.Module | None = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class _ResNet18(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(64, 64, 1), BasicBlock(64, 64, 1))
        self.layer2 = nn.Sequential(BasicBlock(64, 128, 2), BasicBlock(128, 128, 1))
        self.layer3 = nn.Sequential(BasicBlock(128, 256, 2), BasicBlock(256, 256, 1))
        self.layer4 = nn.Sequential(BasicBlock(256, 512, 2), BasicBlock(512, 512, 1))
        self.fc = nn.Linear(512, 1000)  # unused; present in the checkpoint


class ResnetEncoder(nn.Module):
    """``forward(image in [0,1], RGB)`` → five feature maps at 1/2, 1/4, 1/8, 1/16, 1/32."""

    def __init__(self) -> None:
        super().__init__()
        self.encoder = _ResNet18()

    def forward(self, image: Tensor) -> list[Tensor]:
        e = self.encoder
        x = (image - 0.45) / 0.225
        f0 = e.relu(e.bn1(e.conv1(x)))
        f1 = e.layer1(e.maxpool(f0))
        f2 = e.layer2(f1)
        f3 = e.layer3(f2)
        f4 = e.layer4(f3)
        return [f0, f1, f2, f3, f4]


class _Conv3x3(nn.Module):
    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(c_in, c_out, 3)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(self.pad(x))


class _ConvBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.conv = _Conv3x3(c_in, c_out)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.nonlin(self.conv(x))


class DepthDecoder(nn.Module):
    """``forward(features)`` → sigmoid disparities at scales 0 (full) … 3 (1/8), finest first."""

    ENC = (64, 64, 128, 256, 512)
    DEC = (16, 32, 64, 128, 256)

    def __init__(self) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for i in range(4, -1, -1):
            c_in = self.ENC[-1] if i == 4 else self.DEC[i + 1]
            layers.append(_ConvBlock(c_in, self.DEC[i]))  # upconv (i, 0)
            skip = self.ENC[i - 1] if i > 0 else 0
            layers.append(_ConvBlock(self.DEC[i] + skip, self.DEC[i]))  # upconv (i, 1)
        layers += [_Conv3x3(self.DEC[s], 1) for s in range(4)]  # dispconv 0..3
        self.decoder = nn.ModuleList(layers)

    def forward(self, features: list[Tensor]) -> list[Tensor]:
        x = features[-1]
        disps: dict[int, Tensor] = {}
        for n, i in enumerate(range(4, -1, -1)):
            x = self.decoder[2 * n](x)
            x = F.interpolate(x, scale_factor=2.0, mode="nearest")
            if i > 0:
                x = torch.cat([x, features[i - 1]], 1)
            x = self.decoder[2 * n + 1](x)
            if i < 4:
                disps[i] = torch.sigmoid(self.decoder[10 + i](x))
        return [disps[s] for s in range(4)]


class Monodepth2(nn.Module):
    """Encoder + decoder: ``forward(image)`` → sigmoid disparity at full feed resolution (scale 0)."""

    def __init__(self) -> None:
        super().__init__()
        self.encoder = ResnetEncoder()
        self.decoder = DepthDecoder()

    def forward(self, image: Tensor) -> Tensor:
        return self.decoder(self.encoder(image))[0]
