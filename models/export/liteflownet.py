"""LiteFlowNet (Hui et al., CVPR 2018) as DF-VO runs it, in standard PyTorch ops.

State-dict names and shapes equal those of ``network-default.pytorch`` (sniklaus' port), so the
published weights load with ``strict=True``. Differences from that port, all required to match DF-VO:
no mean subtraction and RGB input in [0, 1]; bilinear warping with ``align_corners=True`` semantics
(the weights were trained so); ``+1e-6`` under the square root of the regularisation's brightness
difference; outputs of every pyramid level, each multiplied by ``20·0.5^level`` (level 1 = half the
input resolution, in that level's pixels).

Levels follow the feature pyramid: level 1 is 1/2, level 5 is 1/32 of the input; the decoder runs
from level 5 to level 1, each with matching (cost volume), sub-pixel refinement and regularisation.

Computed once per image (``features``) and reused by every pair the image is in: the feature pyramid,
its 1×1 projections, and the image's share of the two widest convolutions, the first of sub-pixel
refinement and of regularisation (a convolution of a concatenation is the sum of convolutions of its
parts, and the first image's part depends on that image only). The matching warp samples only the
positions its strided cost volume reads. Same function as the reference, different summation order.
"""

from __future__ import annotations

from typing import cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.correlation import band_correlation

__all__ = ["FIRST_INPUTS", "SECOND_INPUTS", "LiteFlowNet", "correlation", "correlation_by_shifts", "warp_backward"]

# indexed by the feature-pyramid level of the reference (2 = half resolution … 6 = 1/32)
_BACKWARD_SCALE = {2: 10.0, 3: 5.0, 4: 2.5, 5: 1.25, 6: 0.625}
_KERNEL = {2: 7, 3: 5, 4: 5, 5: 3, 6: 3}
_FEAT_CHANNELS = {2: 32, 3: 64, 4: 96, 5: 128, 6: 192}


def _lrelu() -> nn.LeakyReLU:
    return nn.LeakyReLU(negative_slope=0.1)


def correlation(first: Tensor, second: Tensor, stride: int) -> Tensor:
    """(B,49,⌈H/s⌉,⌈W/s⌉) cost volume: channel mean of ``first(y,x)·second(y+dy, x+dx)``.

    Displacements (dy, dx) ∈ {−3…3}·stride, dy outer and dx inner; output positions at the stride;
    computed as ``models.correlation.band_correlation`` (batched matrix products, not 49 copies).
    """
    if stride > 1:
        # every displacement is a multiple of the stride, so all shifted samples lie on the stride grid
        # of ``second``: subsample once, then correlate at unit stride
        first, second = first[:, :, ::stride, ::stride], second[:, :, ::stride, ::stride]
    return band_correlation(first, second, 3) * (1.0 / first.shape[1])


def correlation_by_shifts(first: Tensor, second: Tensor, stride: int) -> Tensor:
    """``correlation`` the way the reference's kernel defines it, one shifted product per displacement
    (the PyTorch baseline and the check of ``correlation``)."""
    if stride > 1:
        first, second = first[:, :, ::stride, ::stride], second[:, :, ::stride, ::stride]
    h, w = first.shape[2], first.shape[3]
    padded = F.pad(second, (3, 3, 3, 3))
    shifted = [padded[:, :, dy : dy + h, dx : dx + w] for dy in range(7) for dx in range(7)]
    return torch.cat([(first * x).mean(dim=1, keepdim=True) for x in shifted], dim=1)


def warp_backward(image: Tensor, flow: Tensor, stride: int = 1) -> Tensor:
    """Sample ``image`` at ``p + flow(p)`` (pixels), bilinear, zero padding, pixel-centre exact; with
    ``stride`` s only at ``p`` on the s-grid (equal to the full warp subsampled ``[::s, ::s]``)."""
    h, w = flow.shape[2:]
    xs = torch.linspace(-1.0, 1.0, w, dtype=flow.dtype, device=flow.device).view(1, 1, 1, w)
    ys = torch.linspace(-1.0, 1.0, h, dtype=flow.dtype, device=flow.device).view(1, 1, h, 1)
    if stride > 1:
        flow, xs, ys = flow[:, :, ::stride, ::stride], xs[:, :, :, ::stride], ys[:, :, ::stride]
    b, _, h, w = flow.shape
    xs, ys = xs.expand(b, 1, h, w), ys.expand(b, 1, h, w)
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
        """The reference's computation."""
        feat1, feat2 = self.moduleFeat(feat1), self.moduleFeat(feat2)
        if flow is not None:
            assert self.moduleUpflow is not None
            flow = self.moduleUpflow(flow)
            feat2 = warp_backward(feat2, flow * self.scale)
        return self._increment(correlation_by_shifts(feat1, feat2, self.stride), flow)

    def match(self, proj1: Tensor, proj2: Tensor, flow: Tensor | None) -> Tensor:
        """``forward`` from the projected features (``moduleFeat``) of both images, warping only the
        positions the strided cost volume reads."""
        s = self.stride
        if flow is not None:
            assert self.moduleUpflow is not None
            flow = self.moduleUpflow(flow)
            proj2 = warp_backward(proj2, flow * self.scale, s)
        elif s > 1:
            proj2 = proj2[:, :, ::s, ::s]
        return self._increment(correlation(proj1[:, :, ::s, ::s] if s > 1 else proj1, proj2, 1), flow)

    def _increment(self, cost: Tensor, flow: Tensor | None) -> Tensor:
        corr = F.leaky_relu(cost, 0.1)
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
        self.channels = 64 if level == 2 else _FEAT_CHANNELS[level]
        self.moduleMain = _flow_head(2 * self.channels + 2, level)

    def forward(self, feat1: Tensor, feat2: Tensor, flow: Tensor) -> Tensor:
        """The reference's computation."""
        feat1, feat2 = self.moduleFeat(feat1), self.moduleFeat(feat2)
        feat2 = warp_backward(feat2, flow * self.scale)
        return flow + self.moduleMain(torch.cat([feat1, feat2, flow], 1))

    def first_term(self, proj1: Tensor) -> Tensor:
        """The first image's part of ``moduleMain[0]`` on ``cat([proj1, warped proj2, flow])``, with the bias."""
        conv = cast(nn.Conv2d, self.moduleMain[0])
        return F.conv2d(proj1, conv.weight[:, : self.channels], conv.bias, padding=1)

    def refine(self, first_term: Tensor, proj2: Tensor, flow: Tensor) -> Tensor:
        """``forward`` with the first image's part precomputed (``first_term``)."""
        conv, c = cast(nn.Conv2d, self.moduleMain[0]), self.channels
        warped = warp_backward(proj2, flow * self.scale)
        x = first_term + F.conv2d(warped, conv.weight[:, c : 2 * c], None, padding=1)
        x = x + F.conv2d(flow, conv.weight[:, 2 * c :], None, padding=1)
        return flow + self.moduleMain[1:](x)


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
        """The reference's computation."""
        difference, centred = self._difference(image1, image2, flow)
        return self._average(self.moduleMain(torch.cat([difference, centred, self.moduleFeat(feat1)], 1)), flow)

    def first_term(self, feat1: Tensor) -> Tensor:
        """The first image's part of ``moduleMain[0]`` on ``cat([difference, centred flow, moduleFeat(feat1)])``."""
        conv = cast(nn.Conv2d, self.moduleMain[0])
        return F.conv2d(self.moduleFeat(feat1), conv.weight[:, 3:], conv.bias, padding=1)

    def regularise(self, image1: Tensor, image2: Tensor, first_term: Tensor, flow: Tensor) -> Tensor:
        """``forward`` with the first image's part precomputed (``first_term``)."""
        difference, centred = self._difference(image1, image2, flow)
        conv = cast(nn.Conv2d, self.moduleMain[0])
        x = first_term + F.conv2d(torch.cat([difference, centred], 1), conv.weight[:, :3], None, padding=1)
        return self._average(self.moduleMain[1:](x), flow)

    def _difference(self, image1: Tensor, image2: Tensor, flow: Tensor) -> tuple[Tensor, Tensor]:
        # DF-VO's variant adds 1e-6 under the root (sniklaus' port does not); the output depends on it
        difference = ((image1 - warp_backward(image2, flow * self.scale)).pow(2.0).sum(1, True) + 1e-6).sqrt()
        return difference, flow - flow.mean(dim=(2, 3), keepdim=True)

    def _average(self, features: Tensor, flow: Tensor) -> Tensor:
        dist = self.moduleDist(features)
        dist = dist.pow(2.0).neg()
        dist = (dist - dist.max(1, True)[0]).exp()
        divisor = dist.sum(1, True).reciprocal()
        scale_x = self.moduleScaleX(dist * self._unfold(flow[:, 0:1])) * divisor
        scale_y = self.moduleScaleY(dist * self._unfold(flow[:, 1:2])) * divisor
        return torch.cat([scale_x, scale_y], 1)


def _image_pyramid(image: Tensor, feats: list[Tensor]) -> list[Tensor]:
    """The image at each feature level (bilinear, ``align_corners=False``, each from the one above)."""
    images = [image]
    for feat in feats:
        images.append(F.interpolate(images[-1], size=feat.shape[2:], mode="bilinear", align_corners=False))
    return images[1:]


# What ``features`` returns per image, 21 tensors: the image at levels 1…5 (0–4), the matching
# projections (5–9), the sub-pixel projection at level 1 (10; at levels 2…5 it equals the matching one),
# the sub-pixel first-image terms (11–15) and the regularisation first-image terms (16–20). The decoder
# takes these of the first image and these of the second:
FIRST_INPUTS = (*range(0, 10), *range(11, 21))
SECOND_INPUTS = tuple(range(0, 11))


class LiteFlowNet(nn.Module):
    """``forward(first, second)`` → flows of levels 1…5 (finest first), in each level's pixels.

    Split for reuse: ``features(image)`` once per image, ``decode(...)`` per ordered pair.
    """

    LEVELS = (2, 3, 4, 5, 6)

    def __init__(self) -> None:
        super().__init__()
        self.moduleFeatures = Features()
        self.moduleMatching = nn.ModuleList([Matching(level) for level in self.LEVELS])
        self.moduleSubpixel = nn.ModuleList([Subpixel(level) for level in self.LEVELS])
        self.moduleRegularization = nn.ModuleList([Regularization(level) for level in self.LEVELS])

    def features(self, image: Tensor) -> list[Tensor]:
        """What the decoder needs of one image (layout above; the image pyramid is bilinear,
        ``align_corners=False``)."""
        feats = self.moduleFeatures(image)[1:]
        images = _image_pyramid(image, feats)
        matching = [cast(Matching, m).moduleFeat(f) for m, f in zip(self.moduleMatching, feats, strict=True)]
        subpixel = cast(Subpixel, self.moduleSubpixel[0]).moduleFeat(feats[0])
        projected = [subpixel, *matching[1:]]
        sub_first = [cast(Subpixel, s).first_term(p) for s, p in zip(self.moduleSubpixel, projected, strict=True)]
        regs = self.moduleRegularization
        reg_first = [cast(Regularization, r).first_term(f) for r, f in zip(regs, feats, strict=True)]
        return [*images, *matching, subpixel, *sub_first, *reg_first]

    def decode(self, first: list[Tensor], second: list[Tensor]) -> list[Tensor]:
        """Flows of levels 1…5 (finest first) from the ``FIRST_INPUTS`` of one image's ``features`` and
        the ``SECOND_INPUTS`` of the other's (coarse-to-fine decoding)."""
        images1, match1, sub1, reg1 = first[0:5], first[5:10], first[10:15], first[15:20]
        images2, match2 = second[0:5], second[5:10]
        sub2 = [second[10], *match2[1:]]
        flow: Tensor | None = None
        outputs = []
        for i in range(len(self.LEVELS) - 1, -1, -1):  # level 6 … level 2 of the reference numbering
            flow = cast(Matching, self.moduleMatching[i]).match(match1[i], match2[i], flow)
            flow = cast(Subpixel, self.moduleSubpixel[i]).refine(sub1[i], sub2[i], flow)
            flow = cast(Regularization, self.moduleRegularization[i]).regularise(images1[i], images2[i], reg1[i], flow)
            outputs.append(flow * _BACKWARD_SCALE[self.LEVELS[i]])
        return outputs[::-1]

    def forward(self, first: Tensor, second: Tensor) -> list[Tensor]:
        f1, f2 = self.features(first), self.features(second)
        return self.decode([f1[i] for i in FIRST_INPUTS], [f2[i] for i in SECOND_INPUTS])

    def forward_reference(self, first: Tensor, second: Tensor) -> list[Tensor]:
        """The same flows computed the reference's way, everything per pair (the PyTorch baseline)."""
        feats1, feats2 = self.moduleFeatures(first)[1:], self.moduleFeatures(second)[1:]
        images1, images2 = _image_pyramid(first, feats1), _image_pyramid(second, feats2)
        flow: Tensor | None = None
        outputs = []
        for i in range(len(self.LEVELS) - 1, -1, -1):
            flow = self.moduleMatching[i](feats1[i], feats2[i], flow)
            flow = self.moduleSubpixel[i](feats1[i], feats2[i], flow)
            flow = self.moduleRegularization[i](images1[i], images2[i], feats1[i], flow)
            outputs.append(flow * _BACKWARD_SCALE[self.LEVELS[i]])
        return outputs[::-1]
