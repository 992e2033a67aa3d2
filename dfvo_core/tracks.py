"""Points tracked across frames by chaining the dense forward/backward flow, checked at every hop.

A track's position moves by the forward flow sampled (bilinearly) where it is; the backward flow sampled
at the new position must bring it back within the forward–backward threshold, else the track ends.
New tracks are seeded on a grid where none are, at the strongest image gradient with valid depth.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from dfvo_core.frames import to_gray
from dfvo_core.triangulation import bearings_from_pixels
from dfvo_core.types import FlowPair

__all__ = ["previous_frame_points", "propagate_tracks", "seed_pixels", "seed_strength"]

F64 = NDArray[np.float64]


def _sample(field_hw2: NDArray[np.float32], uv_n2: F64) -> F64:
    """``field_hw2`` bilinearly sampled at ``uv_n2`` (x, y); NaN outside the image."""
    map_n1 = uv_n2.astype(np.float32).reshape(-1, 1, 2)
    out = cv2.remap(field_hw2, map_n1, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    return out.reshape(-1, 2).astype(np.float64)


def propagate_tracks(uv_ref_n2: F64, flow: FlowPair, fb_threshold_px: float, border_px: float = 2.0,
                     images: tuple[NDArray[np.uint8], NDArray[np.uint8]] | None = None,
                     refine_max_px: float = 1.0) -> F64:  # fmt: skip
    """Positions in cur of the tracks at ``uv_ref_n2`` in ref (NaN rows stay NaN; a track that leaves
    the image or fails the forward–backward check becomes NaN). ``images`` (ref, cur): each position
    the flow predicts is refined by pyramidal Lucas–Kanade on the images themselves (dense flow is
    smoothed: under forward motion it lags the expansion by tenths of a pixel a frame, which a chain
    adds up); a refinement that fails or moves it more than ``refine_max_px`` ends the track."""
    if len(uv_ref_n2) == 0:
        return uv_ref_n2.copy()
    h, w = flow.forward_hw2.shape[:2]
    uv_cur = uv_ref_n2 + _sample(flow.forward_hw2, uv_ref_n2)
    refined_ok = np.ones(len(uv_cur), bool)
    if images is not None:
        live = np.flatnonzero(np.isfinite(uv_cur).all(axis=1))
        if len(live):
            ref, cur = (to_gray(im) for im in images)
            p0 = uv_ref_n2[live].astype(np.float32).reshape(-1, 1, 2)
            guess = uv_cur[live].astype(np.float32).reshape(-1, 1, 2)
            p1, status, _ = cv2.calcOpticalFlowPyrLK(
                ref, cur, p0, guess, winSize=(15, 15), maxLevel=1, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.01),
            )  # fmt: skip
            moved = np.linalg.norm(p1.reshape(-1, 2) - uv_cur[live], axis=1)
            good = (status.ravel() == 1) & (moved < refine_max_px)
            uv_cur[live] = p1.reshape(-1, 2).astype(np.float64)
            refined_ok[live[~good]] = False
    inside = (
        (uv_cur[:, 0] >= border_px) & (uv_cur[:, 0] <= w - 1 - border_px)
        & (uv_cur[:, 1] >= border_px) & (uv_cur[:, 1] <= h - 1 - border_px)
    )  # fmt: skip
    back = uv_cur + _sample(flow.backward_hw2, uv_cur)
    fb = np.linalg.norm(back - uv_ref_n2, axis=1)
    ok = inside & np.isfinite(fb) & (fb < fb_threshold_px) & refined_ok
    uv_cur[~ok] = np.nan
    return uv_cur


def previous_frame_points(T_w_prev: F64, depth_prev_hw: NDArray[np.floating], flow: FlowPair, K: F64,
                          step_px: int = 8, fb_threshold_px: float = 0.5) -> tuple[F64, F64]:  # fmt: skip
    """The previous frame's pixels on a ``step_px`` grid, lifted by its depth into the world (``X_w`` (M,3),
    by its pose ``T_w_prev``), and where the forward flow puts them now (M,2): those with depth whose
    forward–backward inconsistency is below ``fb_threshold_px``. Frame-to-frame constraints beside the
    map's points: on exact depth the motion-only refinement on ~230 map points alone wandered along the
    rotation–translation ambiguity by 0.8 mm a frame on a turn, against 0.16 mm for the front end's
    frame-to-frame PnP (``dfvo bench tracks``)."""
    h, w = depth_prev_hw.shape
    ys, xs = np.mgrid[step_px // 2 : h : step_px, step_px // 2 : w : step_px]
    px = np.column_stack([xs.ravel(), ys.ravel()]).astype(np.float64)
    z = depth_prev_hw[ys.ravel(), xs.ravel()].astype(np.float64)
    now = px + flow.forward_hw2[ys.ravel(), xs.ravel()].astype(np.float64)
    fb = np.linalg.norm(now + _sample(flow.backward_hw2, now) - px, axis=1)  # NaN outside the image
    ok = (z > 0) & np.isfinite(z) & (fb < fb_threshold_px)
    X_prev = bearings_from_pixels(px[ok], K) * z[ok, None]
    return X_prev @ T_w_prev[:3, :3].T + T_w_prev[:3, 3], now[ok]


def seed_strength(image_hw: NDArray[np.uint8], depth_hw: NDArray[np.float32], max_depth_step: float = 0.05,
                  edge_margin_px: int = 4) -> NDArray[np.float32]:  # fmt: skip
    """(H,W) squared image gradient where a point may be seeded, -1 elsewhere: no valid depth, depth that
    varies by more than ``max_depth_step`` (relative) within ``edge_margin_px`` (an edge pixel's depth may
    be the other side's), or within 4 px of the border. What :func:`seed_pixels` picks from."""
    gray = to_gray(image_hw)
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
    strength: NDArray[np.float32] = gx * gx + gy * gy
    valid = np.isfinite(depth_hw) & (depth_hw > 0)
    depth = np.where(valid, depth_hw, 0).astype(np.float32)
    kernel = np.ones((2 * edge_margin_px + 1,) * 2, np.uint8)
    big = np.float32(np.finfo(np.float32).max / 4)  # what an invalid pixel counts as nearest (never an edge)
    near, far = cv2.erode(np.where(valid, depth, big).astype(np.float32), kernel), cv2.dilate(depth, kernel)
    strength[~valid | (far > near * np.float32(1 + max_depth_step))] = -1.0
    margin = 4
    strength[:margin], strength[-margin:], strength[:, :margin], strength[:, -margin:] = -1, -1, -1, -1
    return strength


def seed_pixels(
    image_hw: NDArray[np.uint8],
    depth_hw: NDArray[np.float32],
    occupied_n2: F64,
    grid: tuple[int, int],
    per_cell: int,
    at_most: int,
    max_depth_step: float = 0.05,
    consistent_hw: NDArray[np.bool_] | None = None,
    edge_margin_px: int = 4,
    strength_hw: NDArray[np.float32] | None = None,
) -> F64:
    """Up to ``per_cell`` pixels (x, y) in each grid cell holding fewer than ``per_cell`` tracks
    (``occupied_n2``): the strongest gradients with valid depth that varies by less than
    ``max_depth_step`` (relative) within ``edge_margin_px`` of them, at most ``at_most`` in all, in cell
    order (deterministic); ``consistent_hw``: only where it is True. ``strength_hw``: :func:`seed_strength`
    of the same image and depth, computed once for several calls (not modified)."""
    if at_most <= 0:
        return np.zeros((0, 2))
    h, w = depth_hw.shape
    if strength_hw is None:
        strength = seed_strength(image_hw, depth_hw, max_depth_step, edge_margin_px)
    else:
        strength = strength_hw.copy()
    if consistent_hw is not None:  # where the flow into this frame was consistent (it tracks well here)
        strength[~consistent_hw] = -1.0
    rows, cols = grid
    counts = np.zeros((rows, cols), dtype=np.int64)
    if len(occupied_n2):
        cx = np.clip((occupied_n2[:, 0] * cols / w).astype(np.int64), 0, cols - 1)
        cy = np.clip((occupied_n2[:, 1] * rows / h).astype(np.int64), 0, rows - 1)
        np.add.at(counts, (cy, cx), 1)
    seeds: list[tuple[float, float]] = []
    for r in range(rows):
        y0, y1 = r * h // rows, (r + 1) * h // rows
        for c in range(cols):
            need = per_cell - int(counts[r, c])
            if need <= 0:
                continue
            x0, x1 = c * w // cols, (c + 1) * w // cols
            cell = strength[y0:y1, x0:x1]
            flat = cell.ravel()
            k = min(need * 8, flat.size)
            # the strongest few, each at least 3 px from those kept before it
            best = np.argpartition(-flat, k - 1)[:k]
            best = best[np.lexsort((best, -flat[best]))]
            kept: list[tuple[int, int]] = []
            for i in best:
                if flat[i] <= 0 or len(kept) == need:
                    break
                y, x = divmod(int(i), cell.shape[1])
                if all(abs(x - a) + abs(y - b) >= 3 for a, b in kept):
                    kept.append((x, y))
            seeds.extend((float(x0 + x), float(y0 + y)) for x, y in kept)
    return np.array(seeds[:at_most], dtype=np.float64).reshape(-1, 2)
