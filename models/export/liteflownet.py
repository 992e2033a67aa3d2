"""LiteFlowNet (Hui et al., CVPR 2018) as DF-VO runs it, in standard PyTorch ops.

State-dict names and shapes equal those of ``network-default.pytorch`` (sniklaus' port), so the
published weights load with ``strict=True``. Differences from that port, all required to match DF-VO:
no mean subtraction and RGB input in [0, 1]; bilinear warping with ``align_corners=True`` semantics
(the weights were trained so); ``+1e-6`` under the square root of the regularisation's brightness
difference; outputs of every pyramid level, each multiplied by ``20·0.5^level`` (level 1 = half the
input resolution, in that level's pixels).

Levels follow the feature pyramid: level 1 is 1/2, level 5 is 1/32 of the input; the decoder runs
from level 5 to level 1, each with matching (cost volume), sub-pixel refinement and regularisation.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["LiteFlowNet", "correlation", "warp_backward"]

# indexed by the feature-pyramid level of the reference (2 = half resolution … 6 = 1/32)
_BACKWARD_SCALE = {2: 10.0, 3: 5.0, 4: 2.5, 5: 1.25, 6: 0.625}
_KERNEL = {2: 7, 3: 5, 4: 5, 5: 3, 6: 3}
_FEAT_CHANNELS = {2: 32, 3: 64, 4: 96, 5: 128, 6: 192}


def _lrelu() -> nn.LeakyReLU:
    return nn.LeakyReLU(negative_slope=0.1)


def correlation(first: Tensor, second: Tensor, stride: int) -> Tensor:
    """(B,49,⌈H/s⌉,⌈W/s⌉) cost volume: channel mean of ``first(y,x)·second(y+dy, x+dx)``.

    Displacements (dy, dx) ∈ {−3…3}·stride, dy outer and dx inner; output positions at the stride.
    """
    if stride > 1:
        # every displacement is a multiple of the stride, so all shifted samples lie on the stride grid
        # of ``second``: subsample once, then correlate at unit stride (one strided slice, not 49)
        first, second = first[:, :, ::stride, ::stride], second[:, :, ::stride, ::stride]
    h, w = first.shape[2], first.shape[3]
    padded = F.pad(second, (3, 3, 3, 3))
    out = []
    for dy in range(7):
        for dx in range(7):
            out.append((first * padded[:, :, dy : dy + h, dx : dx + w]).mean(dim=1, keepdim=True))
    return torch.cat(out, dim=1)


def warp_backward(image: Tensor, flow: Tensor) -> Tensor:
    """Sample ``image`` at ``p + flow(p)`` (pixels), bilinear, zero padding, pixel-centre exact."""
    b, _, h, w = flow.shape
    xs = torch.linspace(-1.0, 1.0, w, dtype=flow.dtype, device=flow.device).view(1, 1, 1, w).expand(b, 1, h, w)
    ys = torch.linspace(-1.0, 1.0, h, dtype=flow.dtype, device=flow.device).view(1, 1, h, 1).expand(b, 1, h, w)
    grid = torch.cat(
        [xs + flow[:, 0:1] / ((image.shape[3] - 1.0) / 2.0), ys + flow[:, 1:2] / ((image.shape[2] - 1.0) / 2.0)], 1
    )
    return F.grid_sample(image, grid.permute(0, 2, 3, 1), mode="bilinear", padding_mode="zeros", align_corners=True)


class Features(nn.Module):
    """Six-level feature pyramid (32-32-64-96-128-192 channels)."""

    def __init__(self) -> None:
        super().__init__()
        self.moduleOne = nn.Sequential(nn.Conv2d(3, 32, 7, 1, 3), _lrelu())
        self.moduleTwo = nn.Sequential(
            nn.Conv2d(32, 32, 3, 2, 1),
            _lrelu(),
            nn.Conv2d(32, 32, 3, 1, 1),
            _lrelu(),
            nn.Conv2d(32, 32, 3, 1, 1),
            _lrelu(),
        )
        self.moduleThr = nn.Sequential(nn.Conv2d(32, 64, 3, 2, 1), _lrelu(), nn.Conv2d(64, 64, 3, 1, 1), _lrelu())
        self.moduleFou = nn.Sequential(nn.Conv2d(64, 96, 3, 2, 1), _lrelu(), nn.Conv2d(96, 96, 3, 1, 1), _lrelu())
        self.moduleFiv = nn.Sequential(nn.Conv2d(96, 128, 3, 2, 1), _lrelu())
        self.moduleSix = nn.Sequential(nn.Conv2d(128, 192, 3, 2, 1), _lrelu())

    def forward(self, x: Tensor) -> list[Tensor]:
        one = self.moduleOne(x)
        two = self.moduleTwo(one)
        thr = self.moduleThr(two)
        fou = self.moduleFou(thr)
        fiv = self.moduleFiv(fou)
        six = self.moduleSix(fiv)
        return [one, two, thr, fou, fiv, six]


def _level_feat(level: int, out: int | None = None) -> nn.Sequential:
    if out is None:
        return nn.Sequential()
    return nn.Sequential(nn.Conv2d(_FEAT_CHANNELS[level], out, 1, 1, 0), _lrelu())


def _flow_head(c_in: int, level: int) -> nn.Sequential:
    k = _KERNEL[level]
    return nn.Sequential(
        nn.Conv2d(c_in, 128, 3, 1, 1), _lrelu(), nn.Conv2d(128, 64, 3, 1, 1), _lrelu(),
        nn.Conv2d(64, 32, 3, 1, 1), _lrelu(), nn.Conv2d(32, 2, k, 1, (k - 1) // 2),
    )  # fmt: skip


class Matching(nn.Module):
    """Cost volume on warped features and a flow increment (stride 2 + learned upsampling at levels 2–3)."""

    def __init__(self, level: int) -> None:
        super().__init__()
        self.scale = _BACKWARD_SCALE[level]
        self.stride = 2 if level <= 3 else 1
        self.moduleFeat = _level_feat(level, 64 if level == 2 else None)
        self.moduleUpflow = None if level == 6 else nn.ConvTranspose2d(2, 2, 4, 2, 1, bias=False, groups=2)
        self.moduleUpcorr = None if level >= 4 else nn.ConvTranspose2d(49, 49, 4, 2, 1, bias=False, groups=49)
        self.moduleMain = _flow_head(49, level)

    def forward(self, feat1: Tensor, feat2: Tensor, flow: Tensor | None) -> Tensor:
        feat1, feat2 = self.moduleFeat(feat1), self.moduleFeat(feat2)
        if flow is not None:
            assert self.moduleUpflow is not None
            flow = self.moduleUpflow(flow)
            feat2 = warp_backward(feat2, flow * self.scale)
        corr = F.leaky_relu(correlation(feat1, feat2, self.stride), 0.1)
        if self.moduleUpcorr is not None:
            corr = self.moduleUpcorr(corr)
        delta = self.moduleMain(corr)
        return delta if flow is None else flow + delta


class Subpixel(nn.Module):
    """Refines the flow from both feature maps, the second warped by the current flow."""

    def __init__(self, level: int) -> None:
        super().__init__()
        self.scale = _BACKWARD_SCALE[level]
        self.moduleFeat = _level_feat(level, 64 if level == 2 else None)
        channels = 64 if level == 2 else _FEAT_CHANNELS[level]
        self.moduleMain = _flow_head(2 * channels + 2, level)

    def forward(self, feat1: Tensor, feat2: Tensor, flow: Tensor) -> Tensor:
        feat1, feat2 = self.moduleFeat(feat1), self.moduleFeat(feat2)
        feat2 = warp_backward(feat2, flow * self.scale)
        return flow + self.moduleMain(torch.cat([feat1, feat2, flow], 1))


class Regularization(nn.Module):
    """Feature-driven local flow regularisation: a learned, brightness-aware weighted local average."""

    def __init__(self, level: int) -> None:
        super().__init__()
        self.scale = _BACKWARD_SCALE[level]
        k = _KERNEL[level]
        self.unfold = k
        self.moduleFeat = _level_feat(level, 128 if level <= 4 else None)
        c_in = 1 + 2 + (128 if level <= 4 else _FEAT_CHANNELS[level])
        self.moduleMain = nn.Sequential(
            nn.Conv2d(c_in, 128, 3, 1, 1), _lrelu(), nn.Conv2d(128, 128, 3, 1, 1), _lrelu(),
            nn.Conv2d(128, 64, 3, 1, 1), _lrelu(), nn.Conv2d(64, 64, 3, 1, 1), _lrelu(),
            nn.Conv2d(64, 32, 3, 1, 1), _lrelu(), nn.Conv2d(32, 32, 3, 1, 1), _lrelu(),
        )  # fmt: skip
        n = k * k
        if level >= 5:
            self.moduleDist = nn.Sequential(nn.Conv2d(32, n, k, 1, (k - 1) // 2))
        else:
            self.moduleDist = nn.Sequential(
                nn.Conv2d(32, n, (k, 1), 1, ((k - 1) // 2, 0)), nn.Conv2d(n, n, (1, k), 1, (0, (k - 1) // 2))
            )
        self.moduleScaleX = nn.Conv2d(n, 1, 1, 1, 0)
        self.moduleScaleY = nn.Conv2d(n, 1, 1, 1, 0)
        # F.unfold as a fixed one-hot convolution (exports to a plain Conv); not part of the state dict
        self.onehot: Tensor
        self.register_buffer("onehot", torch.eye(n).view(n, 1, k, k), persistent=False)

    def _unfold(self, x: Tensor) -> Tensor:
        return F.conv2d(x, self.onehot, padding=(self.unfold - 1) // 2)

    def forward(self, image1: Tensor, image2: Tensor, feat1: Tensor, flow: Tensor) -> Tensor:
        # DF-VO's variant adds 1e-6 under the root (sniklaus' port does not); the output depends on it
        difference = ((image1 - warp_backward(image2, flow * self.scale)).pow(2.0).sum(1, True) + 1e-6).sqrt()
        centred = flow - flow.mean(dim=(2, 3), keepdim=True)
        dist = self.moduleDist(self.moduleMain(torch.cat([difference, centred, self.moduleFeat(feat1)], 1)))
        dist = dist.pow(2.0).neg()
        dist = (dist - dist.max(1, True)[0]).exp()
        divisor = dist.sum(1, True).reciprocal()
        scale_x = self.moduleScaleX(dist * self._unfold(flow[:, 0:1])) * divisor
        scale_y = self.moduleScaleY(dist * self._unfold(flow[:, 1:2])) * divisor
        return torch.cat([scale_x, scale_y], 1)


class LiteFlowNet(nn.Module):
    """``forward(first, second)`` → flows of levels 1…5 (finest first), in each level's pixels.

    Split for feature reuse: ``features(image)`` once per image, ``decode(...)`` per ordered pair.
    """

    LEVELS = (2, 3, 4, 5, 6)

    def __init__(self) -> None:
        super().__init__()
        self.moduleFeatures = Features()
        self.moduleMatching = nn.ModuleList([Matching(level) for level in self.LEVELS])
        self.moduleSubpixel = nn.ModuleList([Subpixel(level) for level in self.LEVELS])
        self.moduleRegularization = nn.ModuleList([Regularization(level) for level in self.LEVELS])

    def features(self, image: Tensor) -> list[Tensor]:
        """What the decoder needs of one image: the image pyramid (bilinear, ``align_corners=False``) and
        the feature pyramid at levels 1…5, ``[image_1 … image_5, feat_1 … feat_5]``."""
        feats = self.moduleFeatures(image)
        images = [image]
        for level in range(1, 6):
            images.append(F.interpolate(images[-1], size=feats[level].shape[2:], mode="bilinear", align_corners=False))
        return images[1:] + feats[1:]

    def decode(self, pyr1: list[Tensor], pyr2: list[Tensor]) -> list[Tensor]:
        """Flows of levels 1…5 (finest first) from two ``features`` outputs (coarse-to-fine decoding)."""
        images1, feats1 = pyr1[:5], pyr1[5:]
        images2, feats2 = pyr2[:5], pyr2[5:]
        flow: Tensor | None = None
        outputs = []
        for i in range(len(self.LEVELS) - 1, -1, -1):  # level 6 … level 2 of the reference numbering
            flow = self.moduleMatching[i](feats1[i], feats2[i], flow)
            flow = self.moduleSubpixel[i](feats1[i], feats2[i], flow)
            flow = self.moduleRegularization[i](images1[i], images2[i], feats1[i], flow)
            outputs.append(flow * _BACKWARD_SCALE[self.LEVELS[i]])
        return outputs[::-1]

    def forward(self, first: Tensor, second: Tensor) -> list[Tensor]:
        return self.decode(self.features(first), self.features(second))
