"""Training recipe of the default depth network.

Per step, three mini-batches:

* **stereo clips** (the paper's "Stereo Train."): each rectified left/right pair with its previous and
  next frames. Both views are targets; the photometric error 0.85·(1−SSIM)/2 + 0.15·L1 is the per-pixel
  minimum over the source views (the stereo partner and the two temporal neighbours, with identity
  reprojection in the minimum so that static pixels do not pull), plus edge-aware smoothness and
  inverse-depth consistency between the two stereo views. The known baseline fixes the metric scale.
  Block-matching depth of the pair adds a log-depth L1 term where it exists.
* **rendered frames** with exact depth (log-depth L1);
* **sensor-depth frames** (log-depth L1).

Everything is seeded; the number of steps, not a wall clock, ends training.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import Tensor

from models.training.loop import optimise
from models.training.losses import (
    backproject_warp,
    disparity_to_depth,
    edge_aware_smoothness,
    log_depth_l1,
    photometric,
    scale_invariant_log_l1,
)
from models.training.nets import DepthNet

__all__ = ["DepthExample", "DepthRecipe", "StereoClip", "SupervisedSet", "train_depth"]

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class StereoClip:
    """A rectified stereo pair at time k with both views at k−1 and k+1 (grey, working size).

    ``T_prev_cur`` / ``T_next_cur`` move points of the left camera at k into the left camera at k∓1."""

    left: U8
    right: U8
    prev_left: U8
    prev_right: U8
    next_left: U8
    next_right: U8
    K: F64
    baseline_m: float
    T_prev_cur: F64
    T_next_cur: F64
    depth_left_m: F32 | None = None  # block matching, 0 = none


@dataclass(frozen=True)
class DepthExample:
    """One grey image with metric depth (0 = unknown)."""

    image: U8
    depth_m: F32


@dataclass(frozen=True)
class SupervisedSet:
    """Examples with depth and how a step draws from them: ``per_batch`` crops of ``crop_hw`` (None: whole
    images, all of one size), the loss ``weight``, shape only (``scale_invariant``), and ``zoom``: a random
    resize by s in that range before cropping, which divides the depth target by s (a camera-aware network
    judges distance by apparent size, so its targets are the metres of one canonical focal length)."""

    name: str
    examples: list[DepthExample]
    per_batch: int
    crop_hw: tuple[int, int] | None
    weight: float
    scale_invariant: bool = False
    zoom: tuple[float, float] | None = None
    degrade: bool = False  # renders: random blur and sensor noise, as real frames have

    def __post_init__(self) -> None:
        if self.zoom is not None and self.crop_hw is None:
            raise ValueError(f"{self.name}: zoom needs crop_hw (zoomed images differ in size, a batch cannot)")


@dataclass(frozen=True)
class DepthRecipe:
    steps: int = 2400
    seed: int = 0
    lr: float = 1e-3
    clips_per_batch: int = 3
    crop_width: int = 448
    rendered_per_batch: int = 2
    sensor_per_batch: int = 2
    sensor_crop: tuple[int, int] = (192, 320)  # (h, w)
    smoothness: float = 1e-3
    consistency: float = 0.1
    stereo_supervision: float = 0.3
    rendered_supervision: float = 0.2
    sensor_supervision: float = 0.2
    # indoor sensor depth teaches shape only: its metric values (a desk at the bottom of the image)
    # would otherwise leak into street scenes (measured: ~0.85 m predicted over whole kitti/07 frames)
    sensor_scale_invariant: bool = True
    standardise: bool = False  # DepthNet(standardise=…)
    threads: int = 2
    log_every: int = 50
    checkpoint_every: int = 200
    extra: dict[str, str] = field(default_factory=dict)


def _tensor(images: list[U8]) -> Tensor:
    """Grey uint8 images → (B,3,H,W) float in [0,1] (the network takes RGB and averages it)."""
    x = torch.from_numpy(np.stack(images).astype(np.float32) / 255.0)[:, None]
    return x.expand(-1, 3, -1, -1).contiguous()


def _translation(x: float) -> F64:
    T = np.eye(4)
    T[0, 3] = x
    return T


_FLIP = np.diag([-1.0, 1.0, 1.0, 1.0])


@dataclass
class _View:
    """One target view and its sources, after cropping and flipping."""

    target: U8  # cropped
    K_tgt: F64
    K_src: F64  # full width
    x0: int
    sources: list[tuple[U8, F64]]  # (full-width image, T_src_tgt)
    identity: list[U8]  # temporal sources cropped like the target (identity reprojection)
    depth_m: F32 | None


def _views(clip: StereoClip, x0: int, width: int, flip: bool) -> tuple[_View, _View]:
    """Left and right targets of a clip. Flipping mirrors the world (x → −x): left and right swap."""
    b = clip.baseline_m
    T_rl = _translation(-b)  # left-camera point → right-camera point
    T_lr = _translation(b)
    K = clip.K.copy()
    imgs = [clip.left, clip.right, clip.prev_left, clip.prev_right, clip.next_left, clip.next_right]
    T_p, T_n = clip.T_prev_cur, clip.T_next_cur
    if flip:
        W = clip.left.shape[1]
        imgs = [np.ascontiguousarray(i[:, ::-1]) for i in imgs]
        K[0, 2] = W - 1 - K[0, 2]
        # the mirrored left camera is now the right one of a rig whose right camera is the mirrored left
        imgs = [imgs[1], imgs[0], imgs[3], imgs[2], imgs[5], imgs[4]]
        T_p, T_n = _FLIP @ T_p @ _FLIP, _FLIP @ T_n @ _FLIP
        # poses were of the (now right) mirrored left camera: move them to the new left camera
        T_p, T_n = T_lr @ T_p @ T_rl, T_lr @ T_n @ T_rl
    left, right, pl, pr, nl, nr = imgs
    K_crop = K.copy()
    K_crop[0, 2] -= x0
    crop = slice(x0, x0 + width)
    depth = None
    if clip.depth_left_m is not None and not flip:
        depth = np.ascontiguousarray(clip.depth_left_m[:, crop])
    left_view = _View(
        np.ascontiguousarray(left[:, crop]), K_crop, K, x0, [(right, T_rl), (pl, T_p), (nl, T_n)],
        [np.ascontiguousarray(pl[:, crop]), np.ascontiguousarray(nl[:, crop])], depth,
    )  # fmt: skip
    right_view = _View(
        np.ascontiguousarray(right[:, crop]), K_crop, K, x0,
        [(left, T_lr), (pr, T_rl @ T_p @ T_lr), (nr, T_rl @ T_n @ T_lr)],
        [np.ascontiguousarray(pr[:, crop]), np.ascontiguousarray(nr[:, crop])], None,
    )  # fmt: skip
    return left_view, right_view


def _jitter(rng: np.random.Generator) -> Callable[[U8], U8]:
    """The same brightness, contrast and gamma change for all images of one clip."""
    gain, gamma, offset = rng.uniform(0.8, 1.2), rng.uniform(0.8, 1.2), rng.uniform(-10, 10)
    lut = np.clip(255.0 * (np.arange(256) / 255.0) ** gamma * gain + offset, 0, 255).astype(np.uint8)
    return lambda image: lut[image]


def _stereo_loss(net: DepthNet, clips: list[StereoClip], rng: np.random.Generator,
                 recipe: DepthRecipe) -> dict[str, Tensor]:  # fmt: skip
    views: list[_View] = []
    for clip in clips:
        W = clip.left.shape[1]
        x0 = int(rng.integers(0, W - recipe.crop_width + 1))
        jit = _jitter(rng)
        lv, rv = _views(clip, x0, recipe.crop_width, bool(rng.random() < 0.5))
        for v in (lv, rv):
            v.target = jit(v.target)
            v.sources = [(jit(s), T) for s, T in v.sources]
            v.identity = [jit(s) for s in v.identity]
        views += [lv, rv]
    target = _tensor([v.target for v in views])
    disp = net(target)
    depth = disparity_to_depth(disp)
    h, w = target.shape[2:]
    K_tgt = torch.from_numpy(np.stack([v.K_tgt for v in views])).float()
    K_src = torch.from_numpy(np.stack([v.K_src for v in views])).float()
    errors, partner_grids, partner_z = [], None, None
    n_sources = len(views[0].sources)
    for s in range(n_sources):
        src = _tensor([v.sources[s][0] for v in views])
        T = torch.from_numpy(np.stack([v.sources[s][1] for v in views])).float()
        grid, z_src = backproject_warp(depth, K_tgt, K_src, T, tuple(src.shape[2:]))  # type: ignore[arg-type]
        warped = F.grid_sample(src, grid, mode="bilinear", padding_mode="border", align_corners=True)
        err = photometric(warped, target)
        outside = (grid.abs() > 1).any(-1, keepdim=True).permute(0, 3, 1, 2)
        errors.append(torch.where(outside, torch.ones_like(err), err))
        if s == 0:
            partner_grids, partner_z = grid, z_src
    for k in range(len(views[0].identity)):
        ident = _tensor([v.identity[k] for v in views])
        errors.append(photometric(ident, target) + 1e-5 * torch.randn_like(target[:, :1]).abs())
    photo = torch.cat(errors, 1).min(1).values.mean()
    smooth = edge_aware_smoothness(disp, target)
    # inverse-depth consistency: the partner view's prediction at the reprojected pixel
    assert partner_grids is not None and partner_z is not None
    # both views of a clip share the crop: move the grid from full-width to crop coordinates
    W_full = views[0].sources[0][0].shape[1]
    offsets = torch.tensor([float(v.x0) for v in views]).reshape(-1, 1, 1)
    u_crop = (partner_grids[..., 0] + 1.0) * (0.5 * (W_full - 1)) - offsets
    grid_crop = torch.stack([u_crop * (2.0 / (w - 1)) - 1.0, partner_grids[..., 1]], -1)
    order = torch.arange(len(views)).reshape(-1, 2).flip(1).reshape(-1)  # left ↔ right
    partner_inv = (1.0 / depth)[order]
    sampled = F.grid_sample(partner_inv, grid_crop, mode="bilinear", padding_mode="border", align_corners=True)
    inv_z = 1.0 / partner_z.clamp(min=0.1)
    inside = (grid_crop.abs() <= 1).all(-1, keepdim=True).permute(0, 3, 1, 2)
    rel = ((sampled - inv_z).abs() / (sampled + inv_z))[inside]
    consistency = rel.mean() if rel.numel() else depth.sum() * 0.0
    sup_targets = [torch.from_numpy(v.depth_m) if v.depth_m is not None else torch.zeros(h, w) for v in views]
    sup = log_depth_l1(depth[:, 0], torch.stack(sup_targets))
    total = (
        photo + recipe.smoothness * smooth + recipe.consistency * consistency + recipe.stereo_supervision * sup
    )
    return {"total": total, "photo": photo, "smooth": smooth, "consistency": consistency, "stereo_bm": sup}


def _degraded(image: U8, rng: np.random.Generator) -> U8:
    sigma = rng.uniform(0.0, 1.2)
    out = cv2.GaussianBlur(image, (0, 0), sigma) if sigma > 0.3 else image
    noise = rng.normal(0.0, rng.uniform(0.0, 4.0), out.shape)
    return np.asarray(np.clip(out + noise, 0, 255), np.uint8)


def _zoomed(image: U8, depth: F32, s: float) -> tuple[U8, F32]:
    size = (max(1, round(image.shape[1] * s)), max(1, round(image.shape[0] * s)))
    img = cv2.resize(image, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    dep = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST) / np.float32(s)
    return np.asarray(img, np.uint8), np.asarray(dep, np.float32)


def _supervised_loss(net: DepthNet, batch: SupervisedSet, rng: np.random.Generator, smoothness: float) -> Tensor:
    images, depths = [], []
    for i in rng.choice(len(batch.examples), size=batch.per_batch, replace=False):
        ex = batch.examples[int(i)]
        image, depth = ex.image, ex.depth_m
        if batch.zoom is not None and batch.crop_hw is not None:  # (a zoom without a crop is refused)
            ch, cw = batch.crop_hw
            lo = max(batch.zoom[0], ch / image.shape[0], cw / image.shape[1])
            image, depth = _zoomed(image, depth, float(rng.uniform(lo, max(lo, batch.zoom[1]))))
        if batch.crop_hw is not None:
            ch, cw = batch.crop_hw
            y0 = int(rng.integers(0, image.shape[0] - ch + 1))
            x0 = int(rng.integers(0, image.shape[1] - cw + 1))
            image, depth = image[y0 : y0 + ch, x0 : x0 + cw], depth[y0 : y0 + ch, x0 : x0 + cw]
        if rng.random() < 0.5:
            image, depth = image[:, ::-1], depth[:, ::-1]
        image = _jitter(rng)(np.ascontiguousarray(image))
        images.append(_degraded(image, rng) if batch.degrade else image)
        depths.append(np.ascontiguousarray(depth))
    x = _tensor(images)
    disp = net(x)
    target = torch.from_numpy(np.stack(depths))
    pred = disparity_to_depth(disp)[:, 0]
    loss = scale_invariant_log_l1(pred, target) if batch.scale_invariant else log_depth_l1(pred, target)
    return loss + smoothness * edge_aware_smoothness(disp, x)


def train_depth(
    clips: list[StereoClip],
    supervised: list[SupervisedSet],
    recipe: DepthRecipe,
    out_dir: Path,
    log: Callable[[str], None] = print,
) -> DepthNet:
    """Train from scratch on stereo clips (``recipe.clips_per_batch`` a step; none is fine) and the
    ``supervised`` sets; writes ``depth.pt`` (state dict) and ``depth_train.jsonl`` into ``out_dir``."""
    torch.manual_seed(recipe.seed)
    torch.set_num_threads(recipe.threads)
    rng = np.random.default_rng(recipe.seed)
    net = DepthNet(standardise=recipe.standardise)

    def losses(step: int) -> tuple[Tensor, dict[str, Tensor]]:
        parts: dict[str, Tensor] = {}
        total = torch.zeros(())
        if clips and recipe.clips_per_batch:
            picks = rng.choice(len(clips), size=recipe.clips_per_batch, replace=False)
            parts = _stereo_loss(net, [clips[int(i)] for i in picks], rng, recipe)
            total = parts["total"]
        for batch in supervised:
            if batch.examples and batch.per_batch:
                parts[batch.name] = _supervised_loss(net, batch, rng, recipe.smoothness)
                total = total + batch.weight * parts[batch.name]
        return total, parts

    optimise(net, losses, recipe.steps, recipe.lr, out_dir, "depth", recipe.log_every, recipe.checkpoint_every, log)
    return net.eval()
