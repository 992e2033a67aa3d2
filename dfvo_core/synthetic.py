"""Synthetic scenes with exact depth, flow and poses, for tests, benchmarks and the demo sequence.

A street-like scene (ground plane, two façades, a far wall and boxes) and a furnished room (walls,
floor and ceiling 0.5–5 m away, a table, shelves and boxes) are ray-cast analytically, so depth maps
are exact; flow follows from depth and pose, ``q = π(K·T_cur_ref·z·K⁻¹p)``. Surfaces carry
multi-octave value noise in metric surface coordinates, so rendered images are textured consistently
across views (Lambertian, no lighting change). :func:`street_trajectory` drives a car through the
street; :func:`handheld_trajectory` moves a hand-held camera through the room at 30 Hz (object-centred
arcs, rotation-dominant turns, hand tremor).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dfvo_core.camera import Intrinsics
from dfvo_core.photo_texture import PhotoTexture, footprint_m
from dfvo_core.se3 import se3_inverse
from dfvo_core.types import FlowPair

__all__ = [
    "HANDHELD_MOTIONS",
    "PhotoTexture",
    "RoomScene",
    "StreetScene",
    "exact_flow_pair",
    "flow_from_depth",
    "handheld_trajectory",
    "room_views",
    "street_trajectory",
]

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class _Box:
    lo: F64
    hi: F64


def _value_noise(lattice: F64, u: F64, v: F64, wavelengths: tuple[float, ...]) -> F64:
    """Multi-octave value noise in [0, 1] at metric surface coordinates (u, v); octaves fall off by 0.7."""
    out = np.zeros_like(u)
    amp, total = 1.0, 0.0
    n = lattice.shape[0]
    for wavelength in wavelengths:
        x, y = u / wavelength, v / wavelength
        xi, yi = np.floor(x), np.floor(y)
        fx, fy = x - xi, y - yi
        fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
        i0, j0 = xi.astype(np.int64) % n, yi.astype(np.int64) % n
        i1, j1 = (i0 + 1) % n, (j0 + 1) % n
        a = lattice[j0, i0] * (1 - fx) + lattice[j0, i1] * fx
        b = lattice[j1, i0] * (1 - fx) + lattice[j1, i1] * fx
        out += amp * (a * (1 - fy) + b * fy)
        total += amp
        amp *= 0.7
    result: F64 = out / total
    return result


def _rays_world(camera: Intrinsics, T_w_c: F64) -> F64:
    """(H·W, 3) world ray directions scaled so that the ray parameter is the depth (z_cam = 1)."""
    xs, ys = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    rays_c = np.stack([(xs - camera.cx) / camera.fx, (ys - camera.cy) / camera.fy, np.ones_like(xs)], -1)
    out: F64 = rays_c.reshape(-1, 3) @ T_w_c[:3, :3].T
    return out


def _rays_in_view(box: _Box, camera: Intrinsics, T_w_c: F64) -> NDArray[np.intp]:
    """Flat indices of the pixels whose rays can hit ``box``: its corners' image bounding rectangle
    when all are in front of the camera, else every pixel."""
    corners = np.array([[box.lo[0] if i & 1 else box.hi[0], box.lo[1] if i & 2 else box.hi[1],
                         box.lo[2] if i & 4 else box.hi[2]] for i in range(8)])  # fmt: skip
    X = (corners - T_w_c[:3, 3]) @ T_w_c[:3, :3]
    h, w = camera.height, camera.width
    if (X[:, 2] <= 1e-3).any():
        return np.arange(h * w)
    x = camera.fx * X[:, 0] / X[:, 2] + camera.cx
    y = camera.fy * X[:, 1] / X[:, 2] + camera.cy
    x0, x1 = max(int(np.floor(x.min())), 0), min(int(np.ceil(x.max())) + 1, w)
    y0, y1 = max(int(np.floor(y.min())), 0), min(int(np.ceil(y.max())) + 1, h)
    if x0 >= x1 or y0 >= y1:
        return np.zeros(0, dtype=np.intp)
    out: NDArray[np.intp] = (np.arange(y0, y1)[:, None] * w + np.arange(x0, x1)[None, :]).ravel()
    return out


class StreetScene:
    """World frame = camera frame of a camera at the origin: x right, y down, z forward (metres)."""

    def __init__(self, seed: int = 0, ground_y: float = 1.6, half_width: float = 7.0, far_z: float = 150.0,
                 texture: PhotoTexture | None = None, texture_weight: float = 0.6,
                 sky: bool = False) -> None:  # fmt: skip
        """``sky``: façades and the far wall end at a skyline (6–25 m up) and the sky above has no depth."""
        rng = np.random.default_rng(seed)
        self.texture, self.texture_weight = texture, texture_weight
        sky_rng = np.random.default_rng(seed + 1)
        self.skyline = (ground_y - sky_rng.uniform(6.0, 25.0, 3)) if sky else None  # left, right, far: y (down)
        self.sky_grey = float(sky_rng.uniform(150.0, 250.0))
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
        return _value_noise(self.lattice, u, v, (1.6, 0.8, 0.4, 0.2, 0.1))

    def render(self, camera: Intrinsics, T_w_c: F64) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        """(grey image (H,W) uint8, depth (H,W) float32 metres along the optical axis)."""
        h, w = camera.height, camera.width
        o = T_w_c[:3, 3]
        d = _rays_world(camera, T_w_c)
        t_best = np.full(d.shape[0], np.inf)
        surface = np.full(d.shape[0], -1)
        with np.errstate(divide="ignore", invalid="ignore"):
            planes = [(1, self.ground_y), (0, -self.half_width), (0, self.half_width), (2, self.far_z)]
            for sid, (axis, value) in enumerate(planes):
                t = (value - o[axis]) / d[:, axis]
                hit = (t > 1e-6) & (t < t_best)
                if self.skyline is not None and sid > 0:  # above the skyline: no façade there
                    hit &= o[1] + t * d[:, 1] >= self.skyline[sid - 1]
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
        p = o + d * np.where(np.isfinite(t_best), t_best, 0.0)[:, None]  # the sky: anything finite
        u = np.where(surface == 1, p[:, 2], np.where(surface == 2, p[:, 2], p[:, 0]))
        v = np.where(surface == 0, p[:, 2], p[:, 1])
        on_box = surface >= 4
        u = np.where(on_box, p[:, 0] + p[:, 2], u)
        v = np.where(on_box, p[:, 1] + 0.37 * surface, v)
        shade = 0.55 + 0.08 * (surface % 5)
        pattern = self._noise(u + 13.0 * surface, v)
        if self.texture is not None:
            normal = np.choose(np.clip(surface, 0, 4), [1, 0, 0, 2, 0]).astype(np.intp)
            photo = self.texture.sample(u + 13.0 * surface, v, footprint_m(t_best, d, normal, camera.fx))
            pattern = (1 - self.texture_weight) * pattern + self.texture_weight * photo
        grey = 255.0 * np.clip(shade * (0.25 + 1.1 * pattern), 0.0, 1.0)
        sky = ~np.isfinite(t_best)
        if sky.any():  # brighter towards the zenith, a little haze
            up = np.clip(-d[sky, 1] / np.linalg.norm(d[sky], axis=1), 0.0, 1.0)
            haze = 8.0 * self._noise(3.0 * d[sky, 0], 3.0 * up)
            grey[sky] = np.clip(self.sky_grey * (0.85 + 0.15 * up) + haze, 0, 255)
        depth = np.where(np.isfinite(t_best), t_best, 0.0).reshape(h, w).astype(np.float32)
        return grey.reshape(h, w).astype(np.uint8), depth



class RoomScene:
    """A furnished room around the origin (x right, y down, z forward, metres): walls 1.5–4.5 m away,
    floor 1.3 m below and ceiling 1.4 m above the origin, a table with objects, shelves and boxes on
    the floor. Depths seen from inside run from ~0.5 m (objects) to ~5 m (the far corners)."""

    lo = np.array([-2.5, -1.4, -1.5])
    hi = np.array([2.5, 1.3, 4.5])

    def __init__(self, seed: int = 0, texture: PhotoTexture | None = None, texture_weight: float = 0.6) -> None:
        rng = np.random.default_rng(seed)
        self.texture, self.texture_weight = texture, texture_weight
        self.lattice = rng.random((256, 256))
        floor = self.hi[1]
        boxes = [
            _Box(np.array([-0.8, 0.45, 1.4]), np.array([0.8, 0.5, 2.3])),  # table top
            _Box(np.array([-2.5, -0.6, 0.5]), np.array([-2.2, -0.55, 3.5])),  # shelf, left wall
            _Box(np.array([2.1, 0.2, 2.0]), np.array([2.5, floor, 4.0])),  # cabinet, right wall
        ]
        for _ in range(5):  # objects on the table
            w, d, h = rng.uniform(0.08, 0.3, 3)
            x, z = rng.uniform(-0.7, 0.7 - w), rng.uniform(1.45, 2.25 - d)
            boxes.append(_Box(np.array([x, 0.45 - h, z]), np.array([x + w, 0.45, z + d])))
        for _ in range(4):  # boxes on the floor and shelf
            w, d, h = rng.uniform(0.2, 0.6, 3)
            x, z = rng.choice([-1.0, 1.0]) * rng.uniform(1.0, 2.0) - w / 2, rng.uniform(0.5, 4.0 - d)
            boxes.append(_Box(np.array([x, floor - h, z]), np.array([x + w, floor, z + d])))
        self.boxes = boxes

    def render(self, camera: Intrinsics, T_w_c: F64) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        """(grey image (H,W) uint8, depth (H,W) float32 metres along the optical axis); the camera
        must be inside the room."""
        o = T_w_c[:3, 3]
        d = _rays_world(camera, T_w_c)
        n = d.shape[0]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_d = 1.0 / d
            # the room's walls: where each ray leaves the box it starts in
            exits = np.where(d > 0, (self.hi - o) * inv_d, (self.lo - o) * inv_d)
            exits[~np.isfinite(exits)] = np.inf
            axis = np.argmin(exits, axis=1)
            t_best = exits[np.arange(n), axis]
            surface = axis * 2 + (np.take_along_axis(d, axis[:, None], 1)[:, 0] > 0)
            for bid, box in enumerate(self.boxes):
                rays = _rays_in_view(box, camera, T_w_c)
                if rays.size == 0:
                    continue
                ta, tb = (box.lo - o) * inv_d[rays], (box.hi - o) * inv_d[rays]
                t_near_a = np.fmin(ta, tb)
                t_near_a[np.isnan(t_near_a)] = -np.inf
                t_far = np.nanmin(np.fmax(ta, tb), axis=1)
                face = np.argmax(t_near_a, axis=1)
                t_near = t_near_a[np.arange(rays.size), face]
                hit = (t_near <= t_far) & (t_near > 1e-6) & (t_near < t_best[rays])
                sel = rays[hit]
                t_best[sel], axis[sel], surface[sel] = t_near[hit], face[hit], 6 + bid
        p = o + d * t_best[:, None]
        # texture coordinates: the two coordinates across the face, offset per surface
        u = np.where(axis == 0, p[:, 2], p[:, 0]) + 7.3 * surface
        v = np.where(axis == 1, p[:, 2], p[:, 1]) + 3.1 * surface
        shade = 0.5 + 0.07 * (surface % 7)
        texture = _value_noise(self.lattice, u, v, (0.5, 0.25, 0.12, 0.06, 0.03))
        if self.texture is not None:
            photo = self.texture.sample(u, v, footprint_m(t_best, d, axis, camera.fx))
            texture = (1 - self.texture_weight) * texture + self.texture_weight * photo
        grey = 255.0 * np.clip(shade * (0.2 + 1.2 * texture), 0.0, 1.0)
        depth = np.where(np.isfinite(t_best), t_best, 0.0).reshape(camera.height, camera.width).astype(np.float32)
        return grey.reshape(camera.height, camera.width).astype(np.uint8), depth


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



HANDHELD_MOTIONS = ("orbit", "turn", "sweep", "fast-turn")


def _look_at(position: F64, target: F64) -> F64:
    """Camera-to-world rotation looking from ``position`` at ``target`` with the image's y axis down."""
    z = target - position
    z = z / np.linalg.norm(z)
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x = x / np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _rot(rx: float, ry: float, rz: float) -> F64:
    """R = Rz · Ry · Rx (radians): roll about the optical axis last."""
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    out: F64 = Rz @ Ry @ Rx
    return out


def handheld_trajectory(n: int, motion: str = "orbit", seed: int = 0, fps: float = 30.0) -> list[F64]:
    """Camera-to-world poses of a hand-held camera in :class:`RoomScene` at ``fps``.

    ``orbit``: an object-centred arc of ~1.2 cm per frame around the table (starting and ending
    slowly); ``turn``: rotation-dominant roll, pitch and yaw (up to ~1.5°/frame) about a wrist 8 cm
    behind the camera, ~3 mm per frame; ``sweep``: side-to-side and up-and-down translation over the
    desk with small rotations; ``fast-turn``: the turn at 2.2× its speed (2–4°/frame, as TUM fr1/rpy's
    fastest turns). All carry hand tremor (4–9 Hz, ~0.1° and ~0.5 mm).
    """
    if motion not in HANDHELD_MOTIONS:
        raise ValueError(f"motion must be one of {HANDHELD_MOTIONS}, not {motion!r}")
    rng = np.random.default_rng(seed)
    t = np.arange(n) * (2.2 if motion == "fast-turn" else 1.0) / fps
    tremor_f = rng.uniform(4.0, 9.0, (6, 3))
    tremor_phase = rng.uniform(0, 2 * np.pi, (6, 3))
    poses = []
    for k in range(n):
        wobble = np.sin(2 * np.pi * tremor_f * t[k] + tremor_phase).sum(axis=1)
        R_tremor = _rot(*np.deg2rad(0.06 * wobble[:3]))
        dx_tremor = 0.0003 * wobble[3:]
        if motion == "orbit":
            target = np.array([0.0, 0.35, 1.85])
            progress = 0.5 - 0.5 * np.cos(np.pi * k / max(n - 1, 1))  # slow at both ends
            angle = (progress - 0.5) * 0.012 * n / 1.4
            position = target + np.array([1.4 * np.sin(angle), -0.5 + 0.05 * np.sin(t[k]), -1.4 * np.cos(angle)])
            R = _look_at(position, target)
        elif motion in ("turn", "fast-turn"):
            roll, pitch, yaw = (a * np.sin(2 * np.pi * t[k] / p + ph) for a, p, ph in
                                ((0.25, 3.1, 0.3), (0.2, 2.3, 1.1), (0.35, 3.7, 2.0)))  # fmt: skip
            R = _rot(pitch, yaw, roll)
            wrist = np.array([0.0, -0.2, 0.3]) + 0.03 * np.sin(2 * np.pi * t[k] / np.array([2.9, 3.3, 4.1]))
            position = wrist + R @ np.array([0.0, 0.0, 0.08])
        else:
            position = np.array([0.35 * np.sin(2 * np.pi * t[k] / 3.3), -0.3 + 0.15 * np.sin(2 * np.pi * t[k] / 2.1),
                                 0.4 + 0.1 * np.sin(2 * np.pi * t[k] / 4.3)])  # fmt: skip
            R = _look_at(position, np.array([0.0, 0.3, 2.0])) @ _rot(0.0, 0.0, 0.05 * np.sin(t[k]))
        T = np.eye(4)
        T[:3, :3] = R @ R_tremor
        T[:3, 3] = position + dx_tremor
        poses.append(T)
    return poses


def room_views(n: int, seed: int = 0) -> list[F64]:
    """``n`` independent camera-to-world poses inside :class:`RoomScene`, as a hand holds a camera: a
    close look at the table (0.4–1.4 m from a point on it, 20–70° above its plane), a look at the table
    from anywhere, or anywhere around the room (yaw all round, pitch 35° down to 20° up), each with ±10° of
    roll. For depth training, where views need not form a sequence."""
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(n):
        kind = rng.random()
        if kind < 0.4:
            target = np.array([rng.uniform(-0.7, 0.7), 0.45, rng.uniform(1.45, 2.25)])
            r, el, az = rng.uniform(0.4, 1.4), np.deg2rad(rng.uniform(20, 70)), np.deg2rad(rng.uniform(-80, 80))
            offset = r * np.array([np.sin(az) * np.cos(el), -np.sin(el), -np.cos(az) * np.cos(el)])
            position = np.clip(target + offset, RoomScene.lo + 0.55, RoomScene.hi - 0.55)
            R = _look_at(position, target)
        else:
            position = np.array([rng.uniform(-1.8, 1.8), rng.uniform(-0.6, 0.4), rng.uniform(-1.0, 1.0)])
            if kind < 0.7:
                R = _look_at(position, np.array([0.0, 0.45, 1.85]) + rng.normal(0.0, 0.3, 3))
            else:
                R = _rot(0.0, rng.uniform(-np.pi, np.pi), 0.0) @ _rot(np.deg2rad(rng.uniform(-35.0, 20.0)), 0.0, 0.0)
        T = np.eye(4)
        T[:3, :3] = R @ _rot(0.0, 0.0, np.deg2rad(rng.uniform(-10.0, 10.0)))
        T[:3, 3] = position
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
