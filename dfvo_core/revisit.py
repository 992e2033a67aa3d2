"""Returning to older keyframes: the local map's answer to drift when the camera comes back.

The window of :mod:`dfvo_core.local_map` forgets a keyframe six keyframes later, so a hand-held camera
that sweeps back over a desk chains its pose anew each time. Here a keyframe is also *kept*
(:class:`KeyframeArchive`: its pose, its working image, and points chosen in it with their depth); its
pose follows the window's adjustments while it is in the window and stays as it was when it leaves.
At each new keyframe the kept keyframe outside the window that is nearest in position and direction
(:func:`find_revisit`) has its points projected into the new keyframe by the two poses, found there by
pyramidal Lucas–Kanade from those positions, and kept where the forward–backward check agrees. They
then join the window's adjustment with the older keyframe fixed (``LocalMap``). Everything is a pure,
deterministic function of the state and the frame.

The kept points are the map's kind (the strongest gradients with depth, away from depth edges, spread
over a grid), not Shi–Tomasi corners: corners were better on the synthetic turn (4.1 → 2.9 mm) and broke
TUM fr1/rpy (26 → 44 mm; README: The local map).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from dfvo_core.errors import StateError
from dfvo_core.revisit_config import RevisitConfig
from dfvo_core.scale import sample_depth_nearest
from dfvo_core.se3 import se3_inverse
from dfvo_core.tracks import seed_pixels
from dfvo_core.triangulation import bearings_from_pixels

__all__ = ["KEPT_IMAGE_PREFIX", "KeyframeArchive", "Revisit", "find_revisit"]

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
_ARRAYS = ("frames_a", "T_w_a44", "image_ahw", "px_an2", "z_an")
_SMALL = ("frames_a", "T_w_a44", "px_an2", "z_an")  # stored as they are; the images one array per keyframe
KEPT_IMAGE_PREFIX = "revisit_image_"  # + the kept keyframe's index: its image in a state's arrays, written once
_GRID = (12, 16)  # cells the kept points are spread over (3 each, the strongest gradients)
_LK_WINDOW = (21, 21)
_LK_LEVELS = 2
_LK_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)


@dataclass(frozen=True)
class KeyframeArchive:
    """Kept keyframes ``frames_a`` (A,), their world-from-camera poses ``T_w_a44`` (A,4,4), working images
    ``image_ahw`` (A,H,W) grey, and points: pixels ``px_an2`` (A,N,2) with their depth ``z_an`` (A,N)
    (NaN: padding)."""

    frames_a: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    T_w_a44: F64 = field(default_factory=lambda: np.zeros((0, 4, 4)))
    image_ahw: NDArray[np.uint8] = field(default_factory=lambda: np.zeros((0, 0, 0), np.uint8))
    px_an2: F32 = field(default_factory=lambda: np.zeros((0, 0, 2), np.float32))
    z_an: F32 = field(default_factory=lambda: np.zeros((0, 0), np.float32))

    @property
    def empty(self) -> bool:
        return len(self.frames_a) == 0

    @property
    def nbytes(self) -> int:
        return int(sum(getattr(self, name).nbytes for name in _ARRAYS))

    @staticmethod
    def max_nbytes(config: RevisitConfig, height: int, width: int) -> int:
        """The most bytes kept keyframes of ``height`` × ``width`` working images take (their bound in the
        checkpoint): per keyframe its image, its points' pixels and depths, its index and pose."""
        return config.keyframes * (height * width + config.points * (2 * 4 + 4) + 8 + 16 * 8)

    def to_arrays(self) -> dict[str, NDArray[Any]]:
        """The small arrays as they are, and each kept image as an array of its own named by its keyframe
        (``KEPT_IMAGE_PREFIX`` + index): an image never changes while it is kept, so a store can write it
        once rather than with every checkpoint (the service does)."""
        if self.empty:
            return {}
        images = {f"{KEPT_IMAGE_PREFIX}{int(f)}": self.image_ahw[a] for a, f in enumerate(self.frames_a)}
        return {**{f"revisit_{name}": getattr(self, name) for name in _SMALL}, **images}

    @classmethod
    def from_arrays(cls, arrays: dict[str, NDArray[Any]]) -> KeyframeArchive:
        """Inverse of :meth:`to_arrays`; also reads the images stacked in one array (``revisit_image_ahw``,
        checkpoints before they were apart). Images of keyframes no longer kept are ignored."""
        present = [name for name in _SMALL if f"revisit_{name}" in arrays]
        if not present:  # none kept, or a checkpoint from before keyframes were kept
            return cls()
        if len(present) != len(_SMALL):
            raise StateError(f"kept keyframes are incomplete: the state has only {present}")
        small = {name: arrays[f"revisit_{name}"] for name in _SMALL}
        stacked = arrays.get("revisit_image_ahw")
        if stacked is None:
            names = [f"{KEPT_IMAGE_PREFIX}{int(f)}" for f in small["frames_a"]]
            missing = [n for n in names if n not in arrays]
            if missing:
                raise StateError(f"kept keyframes are incomplete: no image {missing[0]}")
            shapes = {arrays[n].shape for n in names}
            if len(shapes) > 1 or any(arrays[n].ndim != 2 or arrays[n].dtype != np.uint8 for n in names):
                raise StateError("kept keyframes are inconsistent: their images differ in shape or type")
            stacked = np.stack([arrays[n] for n in names]) if names else np.zeros((0, 0, 0), np.uint8)
        out = cls(image_ahw=stacked, **small)
        a, n = len(out.frames_a), out.z_an.shape[1] if out.z_an.ndim == 2 else -1
        h, w = out.image_ahw.shape[1:] if out.image_ahw.ndim == 3 else (-1, -1)
        if (out.T_w_a44.shape, out.image_ahw.shape, out.px_an2.shape, out.z_an.shape) != (
            (a, 4, 4), (a, h, w), (a, n, 2), (a, n)
        ):  # fmt: skip
            raise StateError("kept keyframes are inconsistent: their arrays' shapes disagree")
        return out

    def follow(self, frames_k: NDArray[np.int64], T_w_kf_k44: F64) -> KeyframeArchive:
        """The kept keyframes still in the window take the window's (adjusted) poses."""
        if self.empty:
            return self
        where = {int(f): k for k, f in enumerate(frames_k)}
        T = self.T_w_a44.copy()
        for a, f in enumerate(self.frames_a):
            if int(f) in where:
                T[a] = T_w_kf_k44[where[int(f)]]
        return replace(self, T_w_a44=T)

    def keep(self, frame: int, T_w: F64, gray_hw: NDArray[np.uint8], depth_hw: F32, window_frames: NDArray[np.int64],
             config: RevisitConfig, strength_hw: F32) -> KeyframeArchive:  # fmt: skip
        """With this keyframe (its grey working image ``gray_hw``) kept, its points the strongest of
        ``strength_hw`` (:func:`seed_strength`); beyond ``config.keyframes`` the kept keyframe outside the
        window that is nearest another one (position and direction, :func:`_apart`) leaves."""
        if not self.empty and self.image_ahw.shape[1:] != gray_hw.shape:
            raise StateError(f"kept keyframes are {self.image_ahw.shape[1:]}, this frame {gray_hw.shape}")
        frames = np.append(self.frames_a, np.int64(frame))
        poses = np.concatenate([self.T_w_a44, T_w[None]])
        stay = np.arange(len(self.frames_a))  # the kept keyframes that stay, then this one
        if len(frames) > config.keyframes:
            stay = stay[stay != _most_redundant(frames, poses, window_frames)]
        px = seed_pixels(gray_hw, depth_hw, np.zeros((0, 2)), _GRID, 3, config.points, strength_hw=strength_hw)
        n = max(len(px), 0 if self.empty else self.z_an.shape[1])
        px_new = np.full((len(stay) + 1, n, 2), np.nan, np.float32)
        z_new = np.full((len(stay) + 1, n), np.nan, np.float32)
        if not self.empty:
            px_new[:-1, : self.z_an.shape[1]], z_new[:-1, : self.z_an.shape[1]] = self.px_an2[stay], self.z_an[stay]
        px_new[-1, : len(px)], z_new[-1, : len(px)] = px, sample_depth_nearest(depth_hw, px)
        images = np.concatenate([self.image_ahw[stay].reshape(-1, *gray_hw.shape), gray_hw[None]])
        return KeyframeArchive(frames[np.append(stay, len(frames) - 1)], poses[np.append(stay, len(frames) - 1)],
                               images, px_new, z_new)  # fmt: skip


@dataclass(frozen=True)
class Revisit:
    """An older keyframe ``frame`` (pose ``T_w_a44``) whose points ``px_m2`` with depth ``z_m`` were found
    again at ``uv_m2`` in the new keyframe."""

    frame: int
    T_w_a44: F64
    px_m2: F64
    z_m: F64
    uv_m2: F64


_METRES, _DEGREES = 0.02, 5.0  # how far two poses are apart: this much position weighs as much as this angle


def _apart(T_a44: F64, T_b44: F64) -> tuple[F64, F64, F64]:
    """(A,B) metres and degrees between every pose of ``T_a44`` (A,4,4) and of ``T_b44`` (B,4,4), and the
    distance that weighs them together (``_METRES`` as much as ``_DEGREES``)."""
    metres = np.linalg.norm(T_a44[:, None, :3, 3] - T_b44[None, :, :3, 3], axis=-1)
    cos = (np.einsum("aij,bij->ab", T_a44[:, :3, :3], T_b44[:, :3, :3]) - 1.0) / 2.0  # (trace(Ra^T Rb) - 1) / 2
    degrees = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return metres, degrees, metres / _METRES + degrees / _DEGREES


def _most_redundant(frames_a: NDArray[np.int64], T_w_a44: F64, window_frames: NDArray[np.int64]) -> int:
    """The kept keyframe outside the window (else any but the newest) nearest another one; ties: the oldest."""
    outside = np.flatnonzero(~np.isin(frames_a, window_frames))
    candidates = outside if len(outside) else np.arange(len(frames_a) - 1)
    d = _apart(T_w_a44, T_w_a44)[2]
    np.fill_diagonal(d, np.inf)
    return int(candidates[np.argmin(d[candidates].min(axis=1))])


def find_revisit(archive: KeyframeArchive, T_w_cur: F64, gray_hw: NDArray[np.uint8], K: F64,
                 window_frames: NDArray[np.int64], config: RevisitConfig) -> Revisit | None:  # fmt: skip
    """The nearest kept keyframe outside the window within ``max_distance_m`` and ``max_angle_deg`` of
    ``T_w_cur``, with its points found again in the grey image ``gray_hw``; None when there is none, or
    too few are found."""
    if archive.empty:
        return None
    metres, degrees, d = (x[:, 0] for x in _apart(archive.T_w_a44, T_w_cur[None]))
    near = ~np.isin(archive.frames_a, window_frames) & (metres <= config.max_distance_m)
    near &= degrees <= config.max_angle_deg
    if not near.any():
        return None
    best = int(np.argmin(np.where(near, d, np.inf)))
    valid = np.isfinite(archive.z_an[best])
    px, z = archive.px_an2[best][valid].astype(np.float64), archive.z_an[best][valid].astype(np.float64)
    if len(px) < config.min_points:
        return None
    T_cur_a = se3_inverse(T_w_cur) @ archive.T_w_a44[best]
    X_cur = (bearings_from_pixels(px, K) * z[:, None]) @ T_cur_a[:3, :3].T + T_cur_a[:3, 3]
    ahead = X_cur[:, 2] > 1e-6
    guess = (X_cur[ahead] @ K.T)[:, :2] / X_cur[ahead, 2:3]
    px, z = px[ahead], z[ahead]
    uv, ok = _lucas_kanade(archive.image_ahw[best], gray_hw, px, guess, config.fb_threshold_px)
    if ok.sum() < config.min_points:
        return None
    return Revisit(int(archive.frames_a[best]), archive.T_w_a44[best].copy(), px[ok], z[ok], uv[ok])


def _lucas_kanade(image_a: NDArray[np.uint8], image_b: NDArray[np.uint8], px_n2: F64, guess_n2: F64,
                  fb_threshold_px: float) -> tuple[F64, NDArray[np.bool_]]:  # fmt: skip
    """``px_n2`` of ``image_a`` found in ``image_b`` starting from ``guess_n2``, and which of them come back
    within ``fb_threshold_px`` and stay inside the image."""
    p0 = px_n2.astype(np.float32).reshape(-1, 1, 2)
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(image_a, image_b, p0, guess_n2.astype(np.float32).reshape(-1, 1, 2),
                                          winSize=_LK_WINDOW, maxLevel=_LK_LEVELS, criteria=_LK_CRITERIA,
                                          flags=cv2.OPTFLOW_USE_INITIAL_FLOW)  # fmt: skip
    back, st2, _ = cv2.calcOpticalFlowPyrLK(image_b, image_a, p1, p0.copy(), winSize=_LK_WINDOW, maxLevel=_LK_LEVELS,
                                            criteria=_LK_CRITERIA, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)  # fmt: skip
    uv = p1.reshape(-1, 2).astype(np.float64)
    h, w = image_b.shape[:2]
    ok = (st1.ravel() == 1) & (st2.ravel() == 1)
    ok &= np.linalg.norm(back.reshape(-1, 2) - px_n2, axis=1) < fb_threshold_px
    ok &= (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    return uv, ok
