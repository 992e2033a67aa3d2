"""Photographs as surface texture for the synthetic scenes (:mod:`dfvo_core.synthetic`): tiled in metric
surface coordinates and sampled from a pyramid by each pixel's footprint, so that far and grazing surfaces
blur as a camera sees them."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["PhotoTexture", "footprint_m"]

F64 = NDArray[np.float64]


class PhotoTexture:
    """A photograph tiled over the surfaces (``px_per_m`` of its pixels a metre), sampled from a pyramid
    by each pixel's footprint so that far and grazing surfaces blur as a camera sees them. Renders for
    training mix it with the value noise, so that real-photo texture is no cue to the kind of scene."""

    def __init__(self, image_hw: NDArray[np.uint8], px_per_m: float, levels: int = 6) -> None:
        grey = image_hw if image_hw.ndim == 2 else cv2.cvtColor(image_hw, cv2.COLOR_BGR2GRAY)
        level: NDArray[np.float32] = grey.astype(np.float32) / np.float32(255.0)
        self.pyramid = [level]
        for _ in range(levels - 1):
            level = np.asarray(cv2.pyrDown(level), np.float32)
            self.pyramid.append(level)
        self.px_per_m = px_per_m

    def sample(self, u_m: F64, v_m: F64, footprint_m: F64) -> F64:
        """Texture in [0, 1] at metric surface coordinates, each from the pyramid level of its footprint."""
        u_m, v_m = np.nan_to_num(u_m, posinf=0.0, neginf=0.0), np.nan_to_num(v_m, posinf=0.0, neginf=0.0)
        texels = np.maximum(np.nan_to_num(footprint_m * self.px_per_m, posinf=1e6), 1.0)
        choice = np.clip(np.round(np.log2(texels)), 0, len(self.pyramid) - 1).astype(np.intp)
        out = np.zeros(u_m.shape, np.float64)
        for k in np.unique(choice):
            sel = choice == k
            scale, (h, w) = self.px_per_m / 2.0**k, self.pyramid[k].shape
            n = int(sel.sum())
            rows = -(-n // 1024)  # remap takes at most 32767 rows: lay the points out 1024 a row
            x = np.zeros(rows * 1024, np.float32)
            y = np.zeros(rows * 1024, np.float32)
            x[:n], y[:n] = np.mod(u_m[sel] * scale, w), np.mod(v_m[sel] * scale, h)
            grid = cv2.remap(self.pyramid[k], x.reshape(rows, 1024), y.reshape(rows, 1024), cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_WRAP)  # fmt: skip
            out[sel] = grid.ravel()[:n]
        return out


def footprint_m(t: F64, d: F64, normal_axis: NDArray[np.intp], fx: float) -> F64:
    """Metres of surface one pixel covers: distance over focal length, stretched at grazing incidence."""
    length = np.linalg.norm(d, axis=1)
    cos = np.abs(np.take_along_axis(d, normal_axis[:, None], 1)[:, 0]) / length
    out: F64 = t * length / fx / np.maximum(cos, 0.15)
    return out
