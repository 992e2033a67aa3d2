"""The local map: keyframes, points tracked through the flow, and a windowed bundle adjustment.

After the tracker has a frame's pose, :meth:`LocalMap.step` moves the map's tracks into the frame
(:mod:`dfvo_core.tracks`), optionally refines the pose on the map's points (motion-only, robust), and
when the frame is a keyframe (enough parallax, too few tracks left, or too long since the last) adds it
to the window with its observations and the depth there, seeds new points from its depth, and adjusts
the window (:mod:`dfvo_core.bundle`). The pose handed back is what the tracker chains from, so the
map's corrections carry forward. Everything is a pure function of the state and the frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from dfvo_core.bundle import adjust_bundle
from dfvo_core.config import MapConfig
from dfvo_core.correspondences import backward_consistent
from dfvo_core.errors import StateError
from dfvo_core.frames import to_gray
from dfvo_core.revisit import KeyframeArchive, Revisit, find_revisit
from dfvo_core.scale import sample_depth_bilinear
from dfvo_core.se3 import se3_inverse
from dfvo_core.tracks import propagate_tracks, seed_pixels, seed_strength
from dfvo_core.triangulation import bearings_from_pixels
from dfvo_core.types import FlowPair, spread_indices

__all__ = ["LocalMap", "MapState", "MapUpdate"]

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
_ARRAYS = ("frames_k", "T_w_kf_k44", "T_prev_kf_k44", "T_w_anchor_44", "X_w_p3", "obs_kp2", "depth_kp", "uv_p2")


@dataclass(frozen=True)
class MapState:
    """Keyframes ``frames_k`` (K,) with world-from-camera poses ``T_w_kf_k44`` (K,4,4) and the tracker's
    motion from the keyframe before, ``T_prev_kf_k44`` (K,4,4; camera k−1 from camera k, entry 0 unused);
    ``T_w_anchor_44``: the last keyframe's pose as it was handed out (what the tracker chained on from); points
    ``X_w_p3`` (P,3) with their pixels ``obs_kp2`` (K,P,2) and depths ``depth_kp`` (K,P) in each
    keyframe (NaN: not seen / no depth), and where each is in the last frame, ``uv_p2`` (P,2; NaN: lost)."""

    frames_k: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    T_w_kf_k44: F64 = field(default_factory=lambda: np.zeros((0, 4, 4)))
    T_prev_kf_k44: F64 = field(default_factory=lambda: np.zeros((0, 4, 4)))
    T_w_anchor_44: F64 = field(default_factory=lambda: np.eye(4))
    X_w_p3: F64 = field(default_factory=lambda: np.zeros((0, 3)))
    obs_kp2: F32 = field(default_factory=lambda: np.zeros((0, 0, 2), np.float32))
    depth_kp: F32 = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    uv_p2: F64 = field(default_factory=lambda: np.zeros((0, 2)))
    archive: KeyframeArchive = field(default_factory=KeyframeArchive)  # keyframes to return to

    @property
    def empty(self) -> bool:
        return len(self.frames_k) == 0

    @property
    def nbytes(self) -> int:
        return int(sum(getattr(self, name).nbytes for name in _ARRAYS)) + self.archive.nbytes

    def to_arrays(self) -> dict[str, NDArray[Any]]:
        if self.empty:
            return {}
        return {**{f"map_{name}": getattr(self, name) for name in _ARRAYS}, **self.archive.to_arrays()}

    @classmethod
    def from_arrays(cls, arrays: dict[str, NDArray[Any]]) -> MapState:
        present = [name for name in _ARRAYS if f"map_{name}" in arrays]
        if not present:
            return cls()
        if len(present) != len(_ARRAYS):
            raise StateError(f"local map state is incomplete: has only {present}")
        state = cls(**{name: arrays[f"map_{name}"] for name in _ARRAYS}, archive=KeyframeArchive.from_arrays(arrays))
        k, p = len(state.frames_k), len(state.X_w_p3)
        shapes = (state.T_w_kf_k44.shape, state.T_prev_kf_k44.shape, state.T_w_anchor_44.shape, state.obs_kp2.shape,
                  state.depth_kp.shape, state.uv_p2.shape)  # fmt: skip
        if shapes != ((k, 4, 4), (k, 4, 4), (4, 4), (k, p, 2), (k, p), (p, 2)):
            raise StateError("local map state is inconsistent: its arrays' shapes disagree")
        return state


@dataclass(frozen=True)
class MapUpdate:
    T_w_cur: F64  # (4,4) the frame's pose after the map (what the tracker chains from)
    keyframe: bool
    tracked_points: int  # map points seen in this frame
    revisions: tuple[tuple[int, F64], ...] = ()  # (frame index, T_w_kf): the window's free keyframes, adjusted
    refined_on_map: bool = False  # the pose was refined on the map's points
    revisited: int | None = None  # the older keyframe whose points joined this keyframe's adjustment


class LocalMap:
    def __init__(self, K: F64, config: MapConfig, depth_sigma_rel: float, depth_flat_m: float | None) -> None:
        self.K = K
        self.config = config
        self.depth_sigma_rel = depth_sigma_rel
        self.depth_flat_m = depth_flat_m

    def step(self, state: MapState, frame_index: int, T_w_cur: F64, flow: FlowPair | None,
             depth_hw: F32 | None, image_hw: NDArray[np.uint8], measured: bool,
             image_ref_hw: NDArray[np.uint8] | None = None,
             previous: tuple[F64, F64] | None = None) -> tuple[MapState, MapUpdate]:  # fmt: skip
        """The map after this frame and the frame's pose. ``measured``: the tracker measured the pose
        (not extrapolated): only such frames become keyframes or move the map. ``image_ref_hw``: the
        previous frame's image (the tracks are refined on the images). ``previous``: the previous frame's
        points in the world and their pixels in this frame (:func:`~dfvo_core.tracks.previous_frame_points`),
        a share of which (``previous_frame_points``) joins the map's points when the pose is refined."""
        cfg = self.config
        if state.empty:
            if depth_hw is None:  # the map's points start from depth: none yet, no map yet
                return state, MapUpdate(T_w_cur, False, 0)
            return self._new_keyframe(MapState(), frame_index, T_w_cur, depth_hw, image_hw, None, first=True)
        uv = state.uv_p2
        if flow is not None:
            images = (image_ref_hw, image_hw) if cfg.refine_tracks and image_ref_hw is not None else None
            uv = propagate_tracks(uv, flow, cfg.fb_threshold_px, images=images)
        else:  # no flow into this frame: where the tracks are is unknown
            uv = np.full_like(uv, np.nan)
        alive = np.isfinite(uv[:, 0])
        state = replace(state, uv_p2=uv)
        refined = False
        if cfg.track_on_map and measured and alive.sum() >= cfg.min_points:
            X_n3, uv_n2 = state.X_w_p3[alive], uv[alive]
            if previous is not None and cfg.previous_frame_points > 0 and len(previous[0]):
                pick = spread_indices(len(previous[0]), int(cfg.previous_frame_points * len(X_n3)))
                X_n3, uv_n2 = np.concatenate([X_n3, previous[0][pick]]), np.concatenate([uv_n2, previous[1][pick]])
            T_new = self._refine_on_map(T_w_cur, X_n3, uv_n2)
            refined = T_new is not None
            T_w_cur = T_new if T_new is not None else T_w_cur
        if measured and depth_hw is not None and self._is_keyframe(state, frame_index, alive, T_w_cur):
            return self._new_keyframe(state, frame_index, T_w_cur, depth_hw, image_hw, flow, refined=refined)
        return state, MapUpdate(T_w_cur, False, int(alive.sum()), refined_on_map=refined)

    def _is_keyframe(self, state: MapState, frame_index: int, alive: NDArray[np.bool_], T_w_cur: F64) -> bool:
        cfg = self.config
        if frame_index - int(state.frames_k[-1]) >= cfg.keyframe_max_gap:
            return True
        last = state.obs_kp2[-1].astype(np.float64)
        in_last = np.isfinite(last[:, 0])
        both = in_last & alive
        if in_last.sum() == 0 or both.sum() < cfg.keyframe_min_tracked_ratio * in_last.sum():
            return True
        then = last[both]
        if cfg.parallax_without_rotation:  # where the last keyframe's pixels are after the rotation alone
            R_cur_kf = T_w_cur[:3, :3].T @ state.T_w_anchor_44[:3, :3]
            rays = np.column_stack([then, np.ones(len(then))]) @ (self.K @ R_cur_kf @ np.linalg.inv(self.K)).T
            then = rays[:, :2] / rays[:, 2:]
        if not both.any():
            return True
        parallax = float(np.median(np.linalg.norm(state.uv_p2[both] - then, axis=1)))
        return parallax >= cfg.keyframe_parallax_px

    def _new_keyframe(self, state: MapState, frame_index: int, T_w_cur: F64, depth_hw: F32,
                      image_hw: NDArray[np.uint8], flow: FlowPair | None, first: bool = False,
                      refined: bool = False) -> tuple[MapState, MapUpdate]:  # fmt: skip
        cfg = self.config
        uv = state.uv_p2
        alive = np.isfinite(uv[:, 0])
        obs = np.concatenate([state.obs_kp2, uv.astype(np.float32)[None]], axis=0)
        tracked_depth = _depth_at(depth_hw, uv) if cfg.depth_at_every_keyframe else np.full(len(uv), np.nan, np.float32)
        depth = np.concatenate([state.depth_kp, tracked_depth[None]], axis=0)
        frames = np.append(state.frames_k, np.int64(frame_index))
        poses = np.concatenate([state.T_w_kf_k44, T_w_cur[None]], axis=0)
        motion = np.eye(4) if first else se3_inverse(state.T_w_anchor_44) @ T_w_cur
        motions = np.concatenate([state.T_prev_kf_k44, motion[None]], axis=0)
        X = state.X_w_p3
        # new points where the frame has too few tracks, from its depth
        consistent = None
        if flow is not None and cfg.seed_fb_threshold_px is not None:
            consistent = backward_consistent(flow, cfg.seed_fb_threshold_px)
        gray = to_gray(image_hw)
        strength = seed_strength(gray, depth_hw, edge_margin_px=cfg.seed_edge_margin_px)  # shared with the archive
        seeds = seed_pixels(image_hw, depth_hw, uv[alive], cfg.grid, cfg.points_per_cell,
                            cfg.max_points - int(alive.sum()), consistent_hw=consistent,
                            strength_hw=strength)  # fmt: skip
        if len(seeds):
            z = depth_hw[seeds[:, 1].astype(np.intp), seeds[:, 0].astype(np.intp)].astype(np.float64)
            X_new = (T_w_cur[:3, :3] @ (bearings_from_pixels(seeds, self.K) * z[:, None]).T).T + T_w_cur[:3, 3]
            k = len(frames)
            obs_new = np.full((k, len(seeds), 2), np.nan, np.float32)
            obs_new[-1] = seeds
            depth_new = np.full((k, len(seeds)), np.nan, np.float32)
            depth_new[-1] = z
            obs = np.concatenate([obs, obs_new], axis=1)
            depth = np.concatenate([depth, depth_new], axis=1)
            X = np.concatenate([X, X_new], axis=0)
            uv = np.concatenate([uv, seeds], axis=0)
        if len(frames) > cfg.window:  # the oldest keyframe leaves the window
            frames, poses, motions, obs, depth = frames[1:], poses[1:], motions[1:], obs[1:], depth[1:]
        new = MapState(frames, poses, motions, T_w_cur, X, obs, depth, uv, state.archive)
        revisions: tuple[tuple[int, F64], ...] = ()
        revisit = None
        if cfg.bundle_adjustment and not first and len(frames) >= 2:
            if cfg.revisit.enabled:
                revisit = find_revisit(state.archive, T_w_cur, gray, self.K, frames, cfg.revisit)
            new, revisions = self._adjust(new, revisit, depth_hw)
        new = _prune(new, cfg.max_map_points)
        T_w = new.T_w_kf_k44[-1].copy()
        archive = new.archive.follow(new.frames_k, new.T_w_kf_k44)
        if cfg.revisit.enabled:
            archive = archive.keep(frame_index, T_w, gray, depth_hw, new.frames_k, cfg.revisit, strength)
        new = replace(new, T_w_anchor_44=T_w.copy(), archive=archive)
        revisited = None if revisit is None else revisit.frame
        return new, MapUpdate(T_w, True, int(alive.sum()), revisions, refined, revisited)

    def _adjust(self, state: MapState, revisit: Revisit | None = None,
                depth_hw: F32 | None = None) -> tuple[MapState, tuple[tuple[int, F64], ...]]:  # fmt: skip
        """Adjust the window (its oldest keyframe fixed). With ``revisit``, the older keyframe goes first,
        fixed too, and the points found again in the newest keyframe join with their pixels and depth in
        both: the window is pulled back to where that keyframe was."""
        cfg = self.config
        T_c_w = se3_inverse(state.T_w_kf_k44)
        X, obs, depth, motions, fixed = state.X_w_p3, state.obs_kp2, state.depth_kp, state.T_prev_kf_k44, 1
        if revisit is not None and depth_hw is not None:
            T_c_w, X, obs, depth, motions = _with_revisit(state, revisit, depth_hw, self.K, cfg.revisit.adjust_points)
            fixed = 2
        result = adjust_bundle(self.K, T_c_w, X, obs, depth, fixed=fixed,
                               pixel_sigma_px=cfg.pixel_sigma_px, depth_sigma_rel=self.depth_sigma_rel,
                               depth_flat_m=self.depth_flat_m,
                               T_prev_cur_k44=motions if cfg.odometry_prior else None,
                               odometry_sigma_rel=cfg.odometry_sigma_rel, odometry_sigma_deg=cfg.odometry_sigma_deg,
                               huber=cfg.huber_sigma, loss=cfg.robust_loss,
                               max_evaluations=cfg.max_evaluations)  # fmt: skip
        if fixed == 2:  # the older keyframe and its points leave again
            p = state.depth_kp.shape[1]
            result = replace(result, T_c_w_k44=result.T_c_w_k44[1:], X_w_p3=result.X_w_p3[:p],
                             inlier_kp=result.inlier_kp[1:, :p])  # fmt: skip
        T_w_kf = se3_inverse(result.T_c_w_k44)
        outlier = ~result.inlier_kp & np.isfinite(state.obs_kp2[..., 0])
        obs, depth, uv = state.obs_kp2.copy(), state.depth_kp.copy(), state.uv_p2.copy()
        obs[outlier] = np.nan
        depth[outlier] = np.nan
        uv[outlier[-1]] = np.nan  # a track that disagrees with the map in the newest keyframe ends
        new = MapState(state.frames_k, T_w_kf, state.T_prev_kf_k44, state.T_w_anchor_44, result.X_w_p3, obs, depth, uv,
                       state.archive)  # fmt: skip
        revisions = tuple((int(f), T.copy()) for f, T in zip(state.frames_k[1:], T_w_kf[1:], strict=True))
        return new, revisions

    def _refine_on_map(self, T_w_cur: F64, X_w_n3: F64, uv_n2: F64) -> F64 | None:
        """The frame's pose refined on the map points it sees: gated by reprojection, then Levenberg–
        Marquardt on the inliers, twice (None when too few agree)."""
        cfg = self.config
        T_c_w = se3_inverse(T_w_cur)
        rvec: Any = cv2.Rodrigues(T_c_w[:3, :3])[0]
        tvec: Any = T_c_w[:3, 3].copy().reshape(3, 1)
        for gate in (cfg.map_gate_px, 3 * cfg.pixel_sigma_px):
            proj = cv2.projectPoints(X_w_n3, rvec, tvec, self.K, None)[0].reshape(-1, 2)
            inl = np.linalg.norm(proj - uv_n2, axis=1) < gate
            if inl.sum() < cfg.min_points:
                return None
            rvec, tvec = cv2.solvePnPRefineLM(X_w_n3[inl], uv_n2[inl], self.K, None, rvec, tvec)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
        return se3_inverse(T)


def _with_revisit(state: MapState, revisit: Revisit, depth_hw: F32, K: F64,
                  at_most: int) -> tuple[F64, F64, NDArray[np.floating], NDArray[np.floating], F64]:  # fmt: skip
    """The window's (T_c_w (K+1,4,4), X_w (P+M,3), pixels (K+1,P+M,2), depths (K+1,P+M), motions
    (K+1,4,4)) with the older keyframe first and ``at_most`` of its points found again (evenly spread):
    seen there with their depth, and in the newest keyframe with the depth there."""
    pick = spread_indices(len(revisit.px_m2), at_most)
    px, z, uv = revisit.px_m2[pick], revisit.z_m[pick], revisit.uv_m2[pick]
    k, p = state.depth_kp.shape
    m = len(px)
    T_w_a = revisit.T_w_a44
    X_a = (bearings_from_pixels(px, K) * z[:, None]) @ T_w_a[:3, :3].T + T_w_a[:3, 3]
    obs = np.full((k + 1, p + m, 2), np.nan, np.float32)
    depth = np.full((k + 1, p + m), np.nan, np.float32)
    obs[1:, :p], depth[1:, :p] = state.obs_kp2, state.depth_kp
    obs[0, p:], depth[0, p:] = px, z
    obs[-1, p:], depth[-1, p:] = uv, _depth_at(depth_hw, uv)
    T_c_w = se3_inverse(np.concatenate([T_w_a[None], state.T_w_kf_k44]))
    motions = np.concatenate([np.eye(4)[None], state.T_prev_kf_k44])  # entry 1 joins two fixed poses: no effect
    return T_c_w, np.concatenate([state.X_w_p3, X_a]), obs, depth, motions


def _depth_at(depth_hw: F32, uv_n2: F64) -> F32:
    """The depth at each position (NaN: no position, or no depth there), as the scale reads it: bilinear in
    inverse depth between four valid pixels within 10 % of each other (:func:`sample_depth_bilinear`), so a
    point on a depth edge takes no prior from either side."""
    out = np.full(len(uv_n2), np.nan, np.float32)
    ok = np.isfinite(uv_n2[:, 0])
    z = sample_depth_bilinear(depth_hw, uv_n2[ok])
    hit = z > 0
    out[np.flatnonzero(ok)[hit]] = z[hit]
    return out


def _prune(state: MapState, at_most: int) -> MapState:
    """Drop points no keyframe of the window sees any more, then, beyond ``at_most``, the oldest of those
    no longer tracked (the live tracks are bounded by the seeding)."""
    keep: NDArray[np.bool_] = np.asarray(np.isfinite(state.obs_kp2[..., 0]).any(axis=0))
    excess = int(keep.sum()) - at_most
    if excess > 0:
        dead = np.flatnonzero(keep & ~np.isfinite(state.uv_p2[:, 0]))
        keep[dead[:excess]] = False
    if keep.all():
        return state
    return replace(state, X_w_p3=state.X_w_p3[keep], obs_kp2=state.obs_kp2[:, keep], depth_kp=state.depth_kp[:, keep],
                   uv_p2=state.uv_p2[keep])  # fmt: skip


def refined_trajectory(frames: list[tuple[int, F64, bool, tuple[tuple[int, F64], ...]]]) -> dict[int, F64]:
    """Every frame's pose after all later adjustments, from ``(frame index, online T_w_cur, keyframe,
    revisions)`` in order: a keyframe takes its last revision, any other frame moves with the keyframe
    before it (``T_w_kf' · T_w_kf⁻¹ · T_w_f``)."""
    latest: dict[int, F64] = {}
    online: dict[int, F64] = {}
    anchor_of: dict[int, int] = {}
    anchor: int | None = None
    for index, T_w, keyframe, revisions in frames:
        online[index] = T_w
        if keyframe:
            anchor = index
            latest[index] = T_w
        anchor_of[index] = index if anchor is None else anchor
        for kf, T in revisions:
            latest[kf] = T
    out: dict[int, F64] = {}
    for index, T_w in online.items():
        kf = anchor_of[index]
        if index in latest:
            out[index] = latest[index]
        else:
            out[index] = latest[kf] @ se3_inverse(online[kf]) @ T_w if kf in latest else T_w
    return out
