"""``dfvo bench tracks``: the local map against exact ground truth, on the synthetic hand-held scenes and
a synthetic drive (``street``: every frame a keyframe there, so its tracks are also scored from one
keyframe to the next).

Each scene is tracked twice from the same measurements (its exact depth images, DIS flow): by the front
end alone and with the local map. Reported per run: the frame-to-frame pose error against the ground
truth (rotation and translation of ``T_prev_cur``; median and sum over the sequence, the sum being what a
trajectory accumulates), and for the map the error of its tracks: where each live point is in the frame
against where the ground truth puts it, from its newest keyframe observation lifted by that keyframe's
exact depth. So the error since that keyframe, grouped by the frames since it. This tells a drifting
track (the error grows with the frames since the keyframe) from a map whose keyframe poses or points
disagree with each other (small track error, larger pose error): which one limits the map on a motion.
"""

from __future__ import annotations

import itertools
import statistics
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dfvo_core import DfvoConfig
from dfvo_core.local_map import MapState
from dfvo_core.odometry import OdometryState
from dfvo_core.scale import sample_depth_nearest
from dfvo_core.se3 import relative_se3, se3_inverse, so3_angle_deg
from dfvo_core.synthetic import HANDHELD_MOTIONS
from dfvo_core.triangulation import bearings_from_pixels
from models.recipe import DepthKind, FlowKind
from models.registry import resolve_model_set
from service.bench.suite import SYNTHETIC_FRAMES
from service.io.datasets import open_sequence
from service.io.handheld import render_handheld_sequence
from service.io.street import render_street_sequence
from service.runner import build_odometry, recipe_for

__all__ = ["TRACK_SCENES", "bench_tracks", "keyframe_track_errors_px", "map_residuals_px", "track_errors_px"]

F64 = NDArray[np.float64]
HOPS_CAP = 4  # frames since the keyframe: 1, 2, 3 and "4 or more"
TRACK_SCENES = (*HANDHELD_MOTIONS, "street")


def track_errors_px(state: MapState, K: F64, depth_of: dict[int, NDArray[np.floating]],
                    T_w_gt: dict[int, F64], frame: int) -> tuple[int, F64] | None:  # fmt: skip
    """(frames since the newest keyframe, each live track's error in px, in the points' order) in
    ``frame``: its position against the ground truth's projection of the pixel it had in its newest
    keyframe observation, lifted by that keyframe's exact depth. None when the map has no live track
    with such an observation."""
    uv = state.uv_p2
    seen = np.isfinite(state.obs_kp2[..., 0])  # (K,P)
    live = np.isfinite(uv[:, 0]) & seen.any(axis=0)
    if state.empty or not live.any():
        return None
    newest = len(state.frames_k) - 1 - np.argmax(seen[::-1], axis=0)  # each point's newest keyframe
    T_cur_w = se3_inverse(T_w_gt[frame])
    errors = np.full(len(uv), np.nan)
    for k in np.unique(newest[live]):
        kf = int(state.frames_k[k])
        sel = np.flatnonzero(live & (newest == k))
        ok, truth = _where_truth_puts(state.obs_kp2[k, sel], depth_of[kf], T_cur_w @ T_w_gt[kf], K)
        errors[sel[ok]] = np.linalg.norm(truth - uv[sel[ok]], axis=1)
    hops = frame - int(state.frames_k[-1])
    return hops, errors[np.isfinite(errors)]


def keyframe_track_errors_px(state: MapState, K: F64, depth_of: dict[int, NDArray[np.floating]],
                             T_w_gt: dict[int, F64]) -> tuple[int, F64] | None:  # fmt: skip
    """At a keyframe: (frames since the keyframe before, the error in px of each observation in the newest
    keyframe of a point the keyframe before saw too) against the ground truth's projection of that earlier
    observation, lifted by its keyframe's exact depth. The observations the adjustment kept (it drops those
    beyond 3σ). None with fewer than two keyframes or no such point."""
    if len(state.frames_k) < 2:
        return None
    before, newest = int(state.frames_k[-2]), int(state.frames_k[-1])
    both = np.isfinite(state.obs_kp2[-2, :, 0]) & np.isfinite(state.obs_kp2[-1, :, 0])
    if before not in depth_of or not both.any():
        return None
    T_newest_before = se3_inverse(T_w_gt[newest]) @ T_w_gt[before]
    ok, truth = _where_truth_puts(state.obs_kp2[-2, both], depth_of[before], T_newest_before, K)
    return newest - before, np.linalg.norm(truth - state.obs_kp2[-1, both][ok], axis=1)


def map_residuals_px(state: MapState, K: F64, T_w_cur: F64, T_w_gt: dict[int, F64],
                     frame: int) -> tuple[float, float] | None:  # fmt: skip
    """How well the map's live points fit the frame: their median reprojection residual (px) under the
    map's pose ``T_w_cur``, and under the pose ground truth implies, the newest keyframe's estimate moved
    by the true motion since it. Both well above the tracks' own error mean the points disagree with each
    other (seeded in keyframes whose poses differ); both alike, that the fit cannot tell the two poses
    apart. None without live points."""
    live = np.isfinite(state.uv_p2[:, 0])
    if state.empty or not live.any():
        return None
    kf = int(state.frames_k[-1])
    T_w_truth = state.T_w_kf_k44[-1] @ se3_inverse(T_w_gt[kf]) @ T_w_gt[frame]
    X_w, uv = state.X_w_p3[live], state.uv_p2[live]

    def residual(T_w_c: F64) -> float:
        return float(np.median(np.linalg.norm(_project(se3_inverse(T_w_c), X_w, K) - uv, axis=1)))

    return residual(T_w_cur), residual(T_w_truth)


def _where_truth_puts(px_n2: NDArray[np.floating], depth_hw: NDArray[np.floating], T_to_from: F64,
                      K: F64) -> tuple[NDArray[np.bool_], F64]:  # fmt: skip
    """Pixels of a keyframe lifted by its exact depth and seen by the camera ``T_to_from`` (the true motion):
    (which had depth, where those project)."""
    px = px_n2.astype(np.float64)
    z = sample_depth_nearest(depth_hw, px)
    ok = z > 0
    return ok, _project(T_to_from, bearings_from_pixels(px[ok], K) * z[ok, None], K)


def _project(T_c_x: F64, X_x_n3: F64, K: F64) -> F64:
    """(N,2) pixels of points given in frame x, seen by the camera ``T_c_x``."""
    p = (X_x_n3 @ T_c_x[:3, :3].T + T_c_x[:3, 3]) @ K.T
    return p[:, :2] / p[:, 2:]


def _step_errors(poses: dict[int, F64], gt: dict[int, F64]) -> dict[str, float]:
    """Frame-to-frame error against the ground truth: rotation (deg) and translation (mm) of ``T_prev_cur``."""
    frames = sorted(set(poses) & set(gt))
    rot, trans = [], []
    for a, b in itertools.pairwise(frames):
        err = relative_se3(relative_se3(gt[a], gt[b]), relative_se3(poses[a], poses[b]))
        rot.append(so3_angle_deg(err[:3, :3]))
        trans.append(1e3 * float(np.linalg.norm(err[:3, 3])))
    return {"step_rot_deg_p50": statistics.median(rot), "step_rot_deg_sum": float(np.sum(rot)),
            "step_trans_mm_p50": statistics.median(trans), "step_trans_mm_sum": float(np.sum(trans))}  # fmt: skip


def _scene(root: Path, config: DfvoConfig) -> dict[str, Any]:
    seq = open_sequence(root)
    assert seq.ground_truth is not None, "a synthetic scene has ground truth"
    recipe = recipe_for(seq, DepthKind.IMAGE, FlowKind.MODEL, resolve_model_set("default"))
    front_end = build_odometry(seq, recipe, config.merged({"map": {"enabled": False}}))
    with_map = build_odometry(seq, recipe, config.merged({"map": {"enabled": True}}))
    K = front_end.camera_work.K
    states = {"front_end": OdometryState(), "map": OdometryState()}
    poses: dict[str, dict[int, F64]] = {"front_end": {}, "map": {}}
    depth_of: dict[int, NDArray[np.floating]] = {}
    by_hops: dict[int, list[float]] = {}
    at_keyframes: dict[int, list[float]] = {}
    residuals: list[tuple[float, float]] = []
    keyframes, image_ref = 0, None
    for frame in seq.frames(depth=True):  # measured once, tracked by both
        prepared = front_end.preparer.prepare(frame)
        assert front_end.depth_source is not None
        depth = front_end.depth_source.depth(prepared)
        flow = None if image_ref is None else front_end.flow_source.flow_pair(image_ref, prepared.image_work)
        image_ref = prepared.image_work
        states["front_end"], result = front_end.track(states["front_end"], front_end.measurement(prepared, depth, flow))
        poses["front_end"][frame.index] = result.T_w_cur
        measured = with_map.measurement(prepared, depth, flow)
        states["map"], result = with_map.track(states["map"], measured)
        poses["map"][frame.index] = result.T_w_cur
        assert measured.depth_work_hw is not None
        if result.keyframe:  # the exact depth of the window's keyframes, where the tracks start from
            hop = keyframe_track_errors_px(states["map"].map, K, depth_of, seq.ground_truth)
            if hop is not None:
                at_keyframes.setdefault(min(hop[0], HOPS_CAP), []).extend(hop[1].tolist())
            window = set(states["map"].map.frames_k.tolist())
            depth_of = {k: d for k, d in depth_of.items() if k in window} | {frame.index: measured.depth_work_hw}
        keyframes += bool(result.keyframe)
        found = None if result.keyframe else track_errors_px(states["map"].map, K, depth_of, seq.ground_truth,
                                                              frame.index)  # fmt: skip
        if found is not None:
            hops, errors = found
            by_hops.setdefault(min(hops, HOPS_CAP), []).extend(errors.tolist())
            fit = map_residuals_px(states["map"].map, K, result.T_w_cur, seq.ground_truth, frame.index)
            if fit is not None:
                residuals.append(fit)
    tracks, keyframe_tracks = _by_hops(by_hops, "frames_since_keyframe"), _by_hops(at_keyframes, "frames_between")
    out = {name: _step_errors(poses[name], seq.ground_truth) for name in poses}
    fits = np.array(residuals).reshape(-1, 2)
    points = {"points_residual_px_p50": float(np.median(fits[:, 0])) if len(fits) else None,
              "points_residual_truth_pose_px_p50": float(np.median(fits[:, 1])) if len(fits) else None}  # fmt: skip
    return {"frames": len(poses["map"]), "keyframes": keyframes, "front_end": out["front_end"],
            "map": out["map"] | {"tracks": tracks, "keyframe_tracks": keyframe_tracks} | points}  # fmt: skip


def _by_hops(errors: dict[int, list[float]], what: str) -> dict[str, dict[str, Any]]:
    """Median and p90 of the errors per number of frames (the last group: that many or more)."""
    return {
        f"{h}{'+' if h == HOPS_CAP else ''}": {what: h, "tracks": len(e), "error_px_p50": float(np.median(e)),
                                                "error_px_p90": float(np.percentile(e, 90))}
        for h, e in sorted(errors.items())
    }  # fmt: skip


def bench_tracks(motions: list[str] | None = None, cache: Path = Path("runs/cache"),
                 config: DfvoConfig | None = None, frames: int = SYNTHETIC_FRAMES) -> dict[str, Any]:  # fmt: skip
    """Every synthetic hand-held scene and the drive (or ``motions``), rendered once into ``cache`` as the
    suite does (``frames``: fewer than the suite's 120, for a quick look)."""
    config = config or DfvoConfig()
    chosen = motions or list(TRACK_SCENES)
    wrong = [m for m in chosen if m not in TRACK_SCENES]
    if wrong:
        raise ValueError(f"unknown motion {', '.join(wrong)}; choose from {', '.join(TRACK_SCENES)}")
    scenes = {}
    for motion in chosen:
        if motion == "street":
            scenes["synthetic/street"] = _scene(render_street_sequence(cache / "synthetic/street", frames), config)
            continue
        root = render_handheld_sequence(cache / f"synthetic/handheld-{motion}", motion, frames)
        scenes[f"synthetic/handheld-{motion}"] = _scene(root, config)
    return {"scenes": scenes}
