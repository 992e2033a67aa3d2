"""The paper's training losses (DF-VO §IV, after monodepth2 and its flow counterpart)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "backproject_warp",
    "disparity_to_depth",
    "edge_aware_smoothness",
    "fb_consistency",
    "log_depth_l1",
    "photometric",
    "scale_invariant_log_l1",
    "ssim_distance",
]

MIN_DEPTH_M, MAX_DEPTH_M = 0.1, 100.0


def disparity_to_depth(sigmoid: Tensor) -> Tensor:
    lo, hi = 1.0 / MAX_DEPTH_M, 1.0 / MIN_DEPTH_M
    return 1.0 / (lo + (hi - lo) * sigmoid)


def ssim_distance(x: Tensor, y: Tensor) -> Tensor:
    """(1 − SSIM)/2 over 3×3 windows (reflection padded), per pixel, clamped to [0, 1]."""
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    sx = F.avg_pool2d(x * x, 3, 1) - mu_x**2
    sy = F.avg_pool2d(y * y, 3, 1) - mu_y**2
    sxy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    ssim = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (sx + sy + c2))
    return torch.clamp((1 - ssim) / 2, 0, 1)


def photometric(pred: Tensor, target: Tensor) -> Tensor:
    """0.85·(1 − SSIM)/2 + 0.15·L1, per pixel (B,1,H,W)."""
    l1 = (pred - target).abs().mean(1, keepdim=True)
    return 0.85 * ssim_distance(pred, target).mean(1, keepdim=True) + 0.15 * l1


def edge_aware_smoothness(disp: Tensor, image: Tensor, normalise: bool = True) -> Tensor:
    """Gradients of a (B,C,H,W) map, down-weighted at image edges; disparities are divided by their
    mean first (scale invariance), signed maps such as flow are not (``normalise=False``)."""
    d = disp / (disp.mean((2, 3), keepdim=True) + 1e-7) if normalise else disp
    dx, dy = (d[..., :, 1:] - d[..., :, :-1]).abs(), (d[..., 1:, :] - d[..., :-1, :]).abs()
    ix = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1, keepdim=True)
    iy = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def backproject_warp(depth: Tensor, K_tgt: Tensor, K_src: Tensor, T_src_tgt: Tensor,
                     src_hw: tuple[int, int]) -> tuple[Tensor, Tensor]:  # fmt: skip
    """Sampling grid into a source view for each target pixel, and the source-view depth of the
    point (for cross-view depth consistency). depth (B,1,H,W); K (B,3,3); T (B,4,4)."""
    b, _, h, w = depth.shape
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=depth.dtype), torch.arange(w, dtype=depth.dtype), indexing="ij"
    )
    pix = torch.stack([xs, ys, torch.ones_like(xs)], 0).reshape(1, 3, -1).expand(b, 3, -1)
    rays = torch.linalg.solve(K_tgt, pix)  # (B,3,HW)
    pts = rays * depth.reshape(b, 1, -1)
    pts_src = T_src_tgt[:, :3, :3] @ pts + T_src_tgt[:, :3, 3:]
    proj = K_src @ pts_src
    z = proj[:, 2:].clamp(min=1e-3)
    uv = proj[:, :2] / z
    sh, sw = src_hw
    gx = uv[:, 0] * (2.0 / (sw - 1)) - 1.0
    gy = uv[:, 1] * (2.0 / (sh - 1)) - 1.0
    grid = torch.stack([gx, gy], -1).reshape(b, h, w, 2)
    return grid, pts_src[:, 2].reshape(b, 1, h, w)


def log_depth_l1(pred_depth: Tensor, target_depth: Tensor) -> Tensor:
    """Mean |log pred − log target| over pixels with a positive target."""
    valid = target_depth > 0
    if not bool(valid.any()):
        return pred_depth.sum() * 0.0
    return (torch.log(pred_depth[valid]) - torch.log(target_depth[valid])).abs().mean()


def scale_invariant_log_l1(pred_depth: Tensor, target_depth: Tensor) -> Tensor:
    """Per image, mean |log pred − log target − their mean difference| (depth shape, not scale)."""
    losses = []
    for p, t in zip(pred_depth, target_depth, strict=True):
        valid = t > 0
        if bool(valid.any()):
            d = torch.log(p[valid]) - torch.log(t[valid])
            losses.append((d - d.mean()).abs().mean())
    return torch.stack(losses).mean() if losses else pred_depth.sum() * 0.0


def fb_consistency(flow_fwd: Tensor, flow_bwd_warped: Tensor) -> Tensor:
    """|F_fwd(p) + F_bwd(p + F_fwd(p))| per pixel (B,1,H,W): zero where both directions agree."""
    return (flow_fwd + flow_bwd_warped).norm(dim=1, keepdim=True)
