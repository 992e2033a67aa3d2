"""Forward–backward flow consistency and correspondence selection (Zhan et al., ICRA 2020, §III).

Candidates are all ref pixels ``p`` (integer coordinates) paired with ``p + F_fwd(p)`` in cur.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from dfvo_core.config import KeypointConfig, SelectionMethod
from dfvo_core.errors import InvalidInputError
from dfvo_core.types import Correspondences, FlowPair

__all__ = [
    "Selection",
    "backward_consistent",
    "fb_inconsistency_px",
    "select_correspondences",
    "select_global_best_n",
    "select_local_best_n",
    "select_uniform",
]

F32 = NDArray[np.float32]


@dataclass(frozen=True)
class Selection:
    """Selected correspondences, or why selection failed (then the frame falls back to constant motion)."""

    correspondences: Correspondences
    failure: str | None = None


def check_flow_pair(flow: FlowPair) -> tuple[int, int]:
    fwd, bwd = flow.forward_hw2, flow.backward_hw2
    if fwd.ndim != 3 or fwd.shape[2] != 2 or fwd.shape != bwd.shape:
        raise InvalidInputError(f"flow must be two (H,W,2) arrays of one shape, got {fwd.shape} and {bwd.shape}")
    if fwd.shape[0] < 2 or fwd.shape[1] < 2:
        raise InvalidInputError(f"flow maps are too small: {fwd.shape}")
    # one reduction per map: any NaN or inf (or an absurd magnitude) makes the sum non-finite
    if not (np.isfinite(fwd.sum(dtype=np.float64)) and np.isfinite(bwd.sum(dtype=np.float64))):
        raise InvalidInputError("flow contains NaN or inf")
    return fwd.shape[0], fwd.shape[1]


def fb_inconsistency_px(flow: FlowPair, *, validate: bool = True, stride: int = 1) -> F32:
    """(H,W) ``‖F_fwd(p) + F_bwd(p + F_fwd(p))‖`` in pixels; +inf where ``p + F_fwd(p)`` leaves the image.

    The backward flow is sampled bilinearly at pixel-centre coordinates (``align_corners=True``
    semantics). Unlike the reference, which zero-pads and so lets small flows leaving the image pass,
    out-of-image targets are excluded explicitly. ``validate=False``: the caller has already passed the
    pair through :func:`check_flow_pair` (it costs a pass over both maps). ``stride`` > 1: only at every
    stride-th pixel of every stride-th row, a (⌈H/stride⌉, ⌈W/stride⌉) map of the same values.
    """
    h, w = check_flow_pair(flow) if validate else flow.forward_hw2.shape[:2]
    fwd = np.ascontiguousarray(flow.forward_hw2[::stride, ::stride], dtype=np.float32)
    bwd = np.ascontiguousarray(flow.backward_hw2, dtype=np.float32)
    target = np.ascontiguousarray(_pixel_grid(h, w)[::stride, ::stride]) + fwd  # q = p + F_fwd(p)
    bwd_at_q = cv2.remap(bwd, target, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    d = cv2.add(fwd, bwd_at_q)
    diff = np.asarray(cv2.magnitude(d[..., 0], d[..., 1]), dtype=np.float32)
    inside = cv2.inRange(target, (0.0, 0.0), (w - 1.0, h - 1.0))
    diff[inside == 0] = np.inf
    return diff


def backward_consistent(flow: FlowPair, threshold_px: float, stride: int = 1) -> NDArray[np.bool_]:
    """(H,W) (or strided, see :func:`fb_inconsistency_px`) whether each cur pixel's backward flow is consistent
    with the forward flow it lands on (the cur-frame pixels a triangulation or a new map point may use)."""
    reverse = FlowPair(flow.backward_hw2, flow.forward_hw2)
    consistent: NDArray[np.bool_] = fb_inconsistency_px(reverse, validate=False, stride=stride) < threshold_px
    return consistent


@lru_cache(maxsize=8)
def _pixel_grid(h: int, w: int) -> F32:
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    grid: F32 = np.dstack([gx, gy])
    grid.flags.writeable = False
    return grid


def _correspondences_at(flow_fwd: F32, ys: NDArray[np.intp], xs: NDArray[np.intp], score: F32) -> Correspondences:
    kp_ref = np.stack([xs, ys], axis=1).astype(np.float64)
    kp_cur = kp_ref + flow_fwd[ys, xs].astype(np.float64)
    return Correspondences(kp_ref, kp_cur, score[ys, xs].astype(np.float64))


def select_local_best_n(flow: FlowPair, score_hw: F32, config: KeypointConfig) -> Selection:
    """Up to ``num_points / (rows·cols)`` most consistent pixels per grid cell (default 20 in 10x10).

    Cells tile the image exactly: cell (r, c) covers rows ``[⌊H·r/R⌋, ⌊H·(r+1)/R⌋)`` (the reference
    drops the last row and column of every cell). All cells are ranked in one vectorised partition.
    """
    h, w = score_hw.shape
    rows, cols = config.grid_rows, config.grid_cols
    n_valid = int(np.count_nonzero(score_hw < config.fb_threshold_px))
    if n_valid < config.min_valid_ratio * config.num_points:
        return Selection(_empty(), f"only {n_valid} consistent pixels")
    cells = _cell_pixels(h, w, rows, cols)  # (R·C, M) flat pixel indices, padded with h·w
    k = min(max(1, config.num_points // (rows * cols)), cells.shape[1])
    scores = np.append(score_hw.ravel(), np.float32(np.inf))[cells]
    part = np.argpartition(scores, k - 1, axis=1)[:, :k] if k < cells.shape[1] else np.argsort(scores, axis=1)
    vals = np.take_along_axis(scores, part, axis=1)
    order = np.argsort(vals, axis=1, kind="stable")
    part, vals = np.take_along_axis(part, order, axis=1), np.take_along_axis(vals, order, axis=1)
    ok = vals < config.fb_threshold_px
    cells_used = int(np.count_nonzero(ok.any(axis=1)))
    if cells_used < config.min_cell_ratio * rows * cols:
        return Selection(_empty(), f"consistent points in only {cells_used} grid cells")
    ys, xs = np.divmod(np.take_along_axis(cells, part, axis=1)[ok], w)
    return Selection(_correspondences_at(flow.forward_hw2, ys, xs, score_hw))


@lru_cache(maxsize=8)
def _cell_pixels(h: int, w: int, rows: int, cols: int) -> NDArray[np.intp]:
    row_edges = (h * np.arange(rows + 1)) // rows
    col_edges = (w * np.arange(cols + 1)) // cols
    size = int(np.diff(row_edges).max() * np.diff(col_edges).max())
    out = np.full((rows * cols, size), h * w, dtype=np.intp)
    for r in range(rows):
        for c in range(cols):
            ys, xs = np.mgrid[row_edges[r] : row_edges[r + 1], col_edges[c] : col_edges[c + 1]]
            flat = (ys * w + xs).ravel()
            out[r * cols + c, : flat.size] = flat
    out.flags.writeable = False
    return out


def select_global_best_n(flow: FlowPair, score_hw: F32, config: KeypointConfig) -> Selection:
    """The ``num_points`` most consistent pixels of the whole image (ablation; no spatial spreading)."""
    flat = score_hw.ravel()
    finite = np.flatnonzero(np.isfinite(flat))
    if finite.size < 8:
        return Selection(_empty(), "no finite flow")
    k = min(config.num_points, finite.size)
    pick = finite[np.argpartition(flat[finite], k - 1)[:k]]
    ys, xs = np.divmod(pick, score_hw.shape[1])
    return Selection(_correspondences_at(flow.forward_hw2, ys, xs, score_hw))


def select_uniform(flow: FlowPair, score_hw: F32, config: KeypointConfig) -> Selection:
    """A fixed raster pattern of ``num_points`` pixels, no consistency filtering (ablation)."""
    h, w = score_hw.shape
    pick = np.linspace(0, h * w - 1, min(config.num_points, h * w)).astype(np.intp)
    pick = pick[np.isfinite(score_hw.ravel()[pick])]
    ys, xs = np.divmod(pick, w)
    return Selection(_correspondences_at(flow.forward_hw2, ys, xs, score_hw))


def select_correspondences(flow: FlowPair, config: KeypointConfig, *, validate: bool = True) -> Selection:
    """Consistency map, then the configured selection method (``validate``: see :func:`fb_inconsistency_px`)."""
    score = fb_inconsistency_px(flow, validate=validate)
    select = {
        SelectionMethod.LOCAL_BEST_N: select_local_best_n,
        SelectionMethod.GLOBAL_BEST_N: select_global_best_n,
        SelectionMethod.UNIFORM: select_uniform,
    }[config.method]
    return select(flow, score, config)


def _empty() -> Correspondences:
    return Correspondences(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
