"""Synthetic scenes with exact depth, flow and poses, for tests, benchmarks and the demo sequence.

A street-like scene (ground plane, two façades, a far wall and boxes) is ray-cast analytically, so
depth maps are exact; flow follows from depth and pose, ``q = π(K·T_cur_ref·z·K⁻¹p)``. Surfaces carry
multi-octave value noise in metric surface coordinates, so rendered images are textured consistently
across views (Lambertian, no lighting change).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dfvo_core.camera import Intrinsics
from dfvo_core.se3 import se3_inverse
from dfvo_core.types import FlowPair

__all__ = [
    "StreetScene",
    "exact_flow_pair",
    "flow_from_depth",
    "street_trajectory",
]

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class _Box:
    lo: F64
    hi: F64


class StreetScene:
    """World frame = camera frame of a camera at the origin: x right, y down, z forward (metres)."""

    def __init__(self, seed: int = 0, ground_y: float = 1.6, half_width: float = 7.0, far_z: float = 150.0) -> None:
        rng = np.random.default_rng(seed)
        self.ground_y = ground_y
        self.half_width = half_width
        self.far_z = far_z
        self.lattice = rng.random((256, 256))
        boxes = []
        for z in np.arange(8.0, far_z - 20.0, 7.0):
            side = rng.choice([-1.0, 1.0])
            x0 = side * rng.uniform(3.0, 5.5)
            w, d, h = rng.uniform(0.6, 1.5), rng.uniform(0.6, 2.0), rng.uniform(0.8, 3.0)
            lo = np.array([min(x0, x0 + side * w), ground_y - h, z])
            hi = np.array([max(x0, x0 + side * w), ground_y, z + d])
            boxes.append(_Box(lo, hi))
        self.boxes = boxes

    def _noise(self, u: F64, v: F64) -> F64:
        out = np.zeros_like(u)
        amp, total = 1.0, 0.0
        for wavelength in (1.6, 0.8, 0.4, 0.2, 0.1):
            x, y = u / wavelength, v / wavelength
            xi, yi = np.floor(x), np.floor(y)
            fx, fy = x - xi, y - yi
            fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
            i0, j0 = xi.astype(np.int64) % 256, yi.astype(np.int64) % 256
            i1, j1 = (i0 + 1) % 256, (j0 + 1) % 256
            L = self.lattice
            a = L[j0, i0] * (1 - fx) + L[j0, i1] * fx
            b = L[j1, i0] * (1 - fx) + L[j1, i1] * fx
            out += amp * (a * (1 - fy) + b * fy)
            total += amp
            amp *= 0.7
        result: F64 = out / total
        return result

    def render(self, camera: Intrinsics, T_w_c: F64) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        """(grey image (H,W) uint8, depth (H,W) float32 metres along the optical axis)."""
        h, w = camera.height, camera.width
        xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        rays_c = np.stack([(xs - camera.cx) / camera.fx, (ys - camera.cy) / camera.fy, np.ones_like(xs)], -1).reshape(
            -1, 3
        )
        R, o = T_w_c[:3, :3], T_w_c[:3, 3]
        d = rays_c @ R.T  # world directions with z_cam = 1, so the ray parameter is the depth
        t_best = np.full(d.shape[0], np.inf)
        surface = np.full(d.shape[0], -1)
        with np.errstate(divide="ignore", invalid="ignore"):
            planes = [(1, self.ground_y), (0, -self.half_width), (0, self.half_width), (2, self.far_z)]
            for sid, (axis, value) in enumerate(planes):
                t = (value - o[axis]) / d[:, axis]
                hit = (t > 1e-6) & (t < t_best)
                t_best[hit], surface[hit] = t[hit], sid
            inv_d = [1.0 / d[:, a] for a in range(3)]
            for bid, box in enumerate(self.boxes):
                if box.hi[2] < o[2] - 1.0:  # behind the camera
                    continue
                # slab method, one axis at a time (fmax/fmin skip the NaN of 0·inf)
                t_near = np.full(d.shape[0], -np.inf)
                t_far = np.full(d.shape[0], np.inf)
                for a in range(3):
                    ta, tb = (box.lo[a] - o[a]) * inv_d[a], (box.hi[a] - o[a]) * inv_d[a]
                    t_near = np.fmax(t_near, np.fmin(ta, tb))
                    t_far = np.fmin(t_far, np.fmax(ta, tb))
                hit = (t_near <= t_far) & (t_near > 1e-6) & (t_near < t_best)
                t_best[hit], surface[hit] = t_near[hit], 4 + bid
        p = o + d * t_best[:, None]
        u = np.where(surface == 1, p[:, 2], np.where(surface == 2, p[:, 2], p[:, 0]))
        v = np.where(surface == 0, p[:, 2], p[:, 1])
        on_box = surface >= 4
        u = np.where(on_box, p[:, 0] + p[:, 2], u)
        v = np.where(on_box, p[:, 1] + 0.37 * surface, v)
        shade = 0.55 + 0.08 * (surface % 5)
        grey = 255.0 * np.clip(shade * (0.25 + 1.1 * self._noise(u + 13.0 * surface, v)), 0.0, 1.0)
        depth = np.where(np.isfinite(t_best), t_best, 0.0).reshape(h, w).astype(np.float32)
        return grey.reshape(h, w).astype(np.uint8), depth


def street_trajectory(n: int, step_m: float = 0.8, seed: int = 0) -> list[F64]:
    """Camera-to-world poses of a car-like drive: forward motion with gentle weaving and yaw."""
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi)
    poses = []
    for k in range(n):
        s = k * step_m
        x = 1.2 * np.sin(s / 15.0 + phase) - 1.2 * np.sin(phase)
        yaw = 1.2 / 15.0 * np.cos(s / 15.0 + phase) * 0.8
        pitch = 0.004 * np.sin(s / 7.0)
        cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
        R_yaw = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        R_pitch = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
        T = np.eye(4)
        T[:3, :3] = R_yaw @ R_pitch
        T[:3, 3] = [x, 0.02 * np.sin(s / 5.0), s]
        poses.append(T)
    return poses


def flow_from_depth(depth_a_hw: NDArray[np.floating], K: F64, T_b_a: F64) -> NDArray[np.float32]:
    """(H,W,2) flow moving pixels of view a to view b, from a's depth and the motion ``T_b_a``."""
    h, w = depth_a_hw.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    z = depth_a_hw.astype(np.float64)
    X = np.stack([(xs - K[0, 2]) / K[0, 0] * z, (ys - K[1, 2]) / K[1, 1] * z, z], -1)
    Xb = X @ T_b_a[:3, :3].T + T_b_a[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * Xb[..., 0] / Xb[..., 2] + K[0, 2]
        v = K[1, 1] * Xb[..., 1] / Xb[..., 2] + K[1, 2]
    flow = np.stack([u - xs, v - ys], -1)
    flow[~np.isfinite(flow)] = 0.0
    out: NDArray[np.float32] = flow.astype(np.float32)
    return out


def exact_flow_pair(
    depth_ref_hw: NDArray[np.floating], depth_cur_hw: NDArray[np.floating], K: F64, T_ref_cur: F64
) -> FlowPair:
    """Forward and backward flow of a static scene from both depth maps and the relative pose."""
    return FlowPair(
        flow_from_depth(depth_ref_hw, K, se3_inverse(T_ref_cur)),
        flow_from_depth(depth_cur_hw, K, T_ref_cur),
    )
